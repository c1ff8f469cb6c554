# @package _global_
# Suite entry bumps_glossy_noisy: bumps_glossy with Gaussian noise (sigma 0.01) on the samples.
defaults:
  - bumps_glossy
dataset:
  noise: 0.01
suite:
  entry: bumps_glossy_noisy
  variant: glossy_noisy
  note: "bumps: smooth random bumps; glossy (GGX lobe 0.4, roughness 0.25); noise sigma 0.01"
