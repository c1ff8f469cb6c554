# @package _global_
# Suite entry stones_glossy: synthetic stones (raised stones with per-stone albedo), glossy
# (GGX lobe 0.4, roughness 0.25), no noise.
defaults:
  - override /dataset: synthetic
  - override /solver: hfs
dataset:
  family: stones
  isotropic: true
  brdf:
    specular: 0.4
    roughness: 0.25
  noise: 0.0
stages: [dataset, hfs, heightsynth, btfsynth]
suite:
  entry: stones_glossy
  family: stones
  variant: glossy
  note: "stones: raised stones with per-stone albedo; glossy (GGX lobe 0.4, roughness 0.25); no noise"
