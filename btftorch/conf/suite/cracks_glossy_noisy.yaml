# @package _global_
# Suite entry cracks_glossy_noisy: cracks_glossy with Gaussian noise (sigma 0.01) on the samples.
defaults:
  - cracks_glossy
dataset:
  noise: 0.01
suite:
  entry: cracks_glossy_noisy
  variant: glossy_noisy
  note: "cracks: a flat surface with steep cracks; glossy (GGX lobe 0.4, roughness 0.25); noise sigma 0.01"
