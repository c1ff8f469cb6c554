# @package _global_
# Suite entry cracks_glossy: synthetic cracks (a flat surface with steep cracks), glossy (GGX
# lobe 0.4, roughness 0.25), no noise.
defaults:
  - override /dataset: synthetic
  - override /solver: hfs
dataset:
  family: cracks
  isotropic: true
  brdf:
    specular: 0.4
    roughness: 0.25
  noise: 0.0
stages: [dataset, hfs, heightsynth, btfsynth]
suite:
  entry: cracks_glossy
  family: cracks
  variant: glossy
  note: "cracks: a flat surface with steep cracks; glossy (GGX lobe 0.4, roughness 0.25); no noise"
