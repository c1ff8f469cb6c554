# @package _global_
# Suite entry bumps_glossy: synthetic bumps (smooth random bumps), glossy (GGX lobe 0.4,
# roughness 0.25), no noise.
defaults:
  - override /dataset: synthetic
  - override /solver: hfs
dataset:
  family: bumps
  isotropic: true
  brdf:
    specular: 0.4
    roughness: 0.25
  noise: 0.0
stages: [dataset, hfs, heightsynth, btfsynth]
suite:
  entry: bumps_glossy
  family: bumps
  variant: glossy
  note: "bumps: smooth random bumps; glossy (GGX lobe 0.4, roughness 0.25); no noise"
