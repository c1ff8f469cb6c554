# @package _global_
# Suite entry weave_diffuse_noisy: weave_diffuse with Gaussian noise (sigma 0.01) on the samples.
defaults:
  - weave_diffuse
dataset:
  noise: 0.01
suite:
  entry: weave_diffuse_noisy
  variant: diffuse_noisy
  note: "weave: a woven lattice (height synthesis is known to fail on it); Lambertian (no lobe); noise sigma 0.01"
