# @package _global_
# Suite entry weave_diffuse: synthetic weave (a woven lattice (height synthesis is known to
# fail on it)), Lambertian (no lobe), no noise.
defaults:
  - override /dataset: synthetic
  - override /solver: hfs
dataset:
  family: weave
  isotropic: true
  brdf:
    specular: 0.0
    roughness: 0.3
  noise: 0.0
stages: [dataset, hfs, heightsynth, btfsynth]
suite:
  entry: weave_diffuse
  family: weave
  variant: diffuse
  note: "weave: a woven lattice (height synthesis is known to fail on it); Lambertian (no lobe); no noise"
