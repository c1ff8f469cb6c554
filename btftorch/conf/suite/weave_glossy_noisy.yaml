# @package _global_
# Suite entry weave_glossy_noisy: weave_glossy with Gaussian noise (sigma 0.01) on the samples.
defaults:
  - weave_glossy
dataset:
  noise: 0.01
suite:
  entry: weave_glossy_noisy
  variant: glossy_noisy
  note: "weave: a woven lattice (height synthesis is known to fail on it); glossy (GGX lobe 0.4, roughness 0.25); noise sigma 0.01"
