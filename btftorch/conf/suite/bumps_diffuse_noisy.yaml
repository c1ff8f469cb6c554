# @package _global_
# Suite entry bumps_diffuse_noisy: bumps_diffuse with Gaussian noise (sigma 0.01) on the samples.
defaults:
  - bumps_diffuse
dataset:
  noise: 0.01
suite:
  entry: bumps_diffuse_noisy
  variant: diffuse_noisy
  note: "bumps: smooth random bumps; Lambertian (no lobe); noise sigma 0.01"
