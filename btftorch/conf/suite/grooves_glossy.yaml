# @package _global_
# Suite entry grooves_glossy: synthetic grooves (parallel grooves: anisotropic, references are
# not rotated), glossy (GGX lobe 0.4, roughness 0.25), no noise.
defaults:
  - override /dataset: synthetic
  - override /solver: hfs
dataset:
  family: grooves
  isotropic: false
  brdf:
    specular: 0.4
    roughness: 0.25
  noise: 0.0
stages: [dataset, hfs, heightsynth, btfsynth]
suite:
  entry: grooves_glossy
  family: grooves
  variant: glossy
  note: "grooves: parallel grooves: anisotropic, references are not rotated; glossy (GGX lobe 0.4, roughness 0.25); no noise"
