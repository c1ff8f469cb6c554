# @package _global_
# Suite entry grooves_diffuse: synthetic grooves (parallel grooves: anisotropic, references are
# not rotated), Lambertian (no lobe), no noise.
defaults:
  - override /dataset: synthetic
  - override /solver: hfs
dataset:
  family: grooves
  isotropic: false
  brdf:
    specular: 0.0
    roughness: 0.3
  noise: 0.0
stages: [dataset, hfs, heightsynth, btfsynth]
suite:
  entry: grooves_diffuse
  family: grooves
  variant: diffuse
  note: "grooves: parallel grooves: anisotropic, references are not rotated; Lambertian (no lobe); no noise"
