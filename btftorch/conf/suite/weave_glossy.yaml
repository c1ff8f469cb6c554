# @package _global_
# Suite entry weave_glossy: synthetic weave (a woven lattice (height synthesis is known to fail
# on it)), glossy (GGX lobe 0.4, roughness 0.25), no noise.
defaults:
  - override /dataset: synthetic
  - override /solver: hfs
dataset:
  family: weave
  isotropic: true
  brdf:
    specular: 0.4
    roughness: 0.25
  noise: 0.0
stages: [dataset, hfs, heightsynth, btfsynth]
suite:
  entry: weave_glossy
  family: weave
  variant: glossy
  note: "weave: a woven lattice (height synthesis is known to fail on it); glossy (GGX lobe 0.4, roughness 0.25); no noise"
