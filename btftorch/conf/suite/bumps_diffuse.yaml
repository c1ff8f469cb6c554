# @package _global_
# Suite entry bumps_diffuse: synthetic bumps (smooth random bumps), Lambertian (no lobe), no
# noise.
defaults:
  - override /dataset: synthetic
  - override /solver: hfs
dataset:
  family: bumps
  isotropic: true
  brdf:
    specular: 0.0
    roughness: 0.3
  noise: 0.0
stages: [dataset, hfs, heightsynth, btfsynth]
suite:
  entry: bumps_diffuse
  family: bumps
  variant: diffuse
  note: "bumps: smooth random bumps; Lambertian (no lobe); no noise"
