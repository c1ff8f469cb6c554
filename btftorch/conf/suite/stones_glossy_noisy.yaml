# @package _global_
# Suite entry stones_glossy_noisy: stones_glossy with Gaussian noise (sigma 0.01) on the samples.
defaults:
  - stones_glossy
dataset:
  noise: 0.01
suite:
  entry: stones_glossy_noisy
  variant: glossy_noisy
  note: "stones: raised stones with per-stone albedo; glossy (GGX lobe 0.4, roughness 0.25); noise sigma 0.01"
