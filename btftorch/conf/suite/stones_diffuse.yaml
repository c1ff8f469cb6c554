# @package _global_
# Suite entry stones_diffuse: synthetic stones (raised stones with per-stone albedo),
# Lambertian (no lobe), no noise.
defaults:
  - override /dataset: synthetic
  - override /solver: hfs
dataset:
  family: stones
  isotropic: true
  brdf:
    specular: 0.0
    roughness: 0.3
  noise: 0.0
stages: [dataset, hfs, heightsynth, btfsynth]
suite:
  entry: stones_diffuse
  family: stones
  variant: diffuse
  note: "stones: raised stones with per-stone albedo; Lambertian (no lobe); no noise"
