# @package _global_
# Suite entry cracks_diffuse_noisy: cracks_diffuse with Gaussian noise (sigma 0.01) on the samples.
defaults:
  - cracks_diffuse
dataset:
  noise: 0.01
suite:
  entry: cracks_diffuse_noisy
  variant: diffuse_noisy
  note: "cracks: a flat surface with steep cracks; Lambertian (no lobe); noise sigma 0.01"
