# @package _global_
# Suite entry stones_diffuse_noisy: stones_diffuse with Gaussian noise (sigma 0.01) on the samples.
defaults:
  - stones_diffuse
dataset:
  noise: 0.01
suite:
  entry: stones_diffuse_noisy
  variant: diffuse_noisy
  note: "stones: raised stones with per-stone albedo; Lambertian (no lobe); noise sigma 0.01"
