# @package _global_
# Suite entry grooves_glossy_noisy: grooves_glossy with Gaussian noise (sigma 0.01) on the samples.
defaults:
  - grooves_glossy
dataset:
  noise: 0.01
suite:
  entry: grooves_glossy_noisy
  variant: glossy_noisy
  note: "grooves: parallel grooves: anisotropic, references are not rotated; glossy (GGX lobe 0.4, roughness 0.25); noise sigma 0.01"
