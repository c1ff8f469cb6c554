# @package _global_
# Suite entry grooves_diffuse_noisy: grooves_diffuse with Gaussian noise (sigma 0.01) on the samples.
defaults:
  - grooves_diffuse
dataset:
  noise: 0.01
suite:
  entry: grooves_diffuse_noisy
  variant: diffuse_noisy
  note: "grooves: parallel grooves: anisotropic, references are not rotated; Lambertian (no lobe); noise sigma 0.01"
