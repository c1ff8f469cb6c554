# @package _global_
# Suite entry cracks_diffuse: synthetic cracks (a flat surface with steep cracks), Lambertian
# (no lobe), no noise.
defaults:
  - override /dataset: synthetic
  - override /solver: hfs
dataset:
  family: cracks
  isotropic: true
  brdf:
    specular: 0.0
    roughness: 0.3
  noise: 0.0
stages: [dataset, hfs, heightsynth, btfsynth]
suite:
  entry: cracks_diffuse
  family: cracks
  variant: diffuse
  note: "cracks: a flat surface with steep cracks; Lambertian (no lobe); no noise"
