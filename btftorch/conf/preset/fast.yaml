# @package _global_
# Preset fast: a quick look, seconds instead of minutes. 64 x 64 synthetic surfaces (a
# capture averaged 8 x 8); height from shading in 2 continuation stages of at most 10 L-BFGS
# iterations each (BENCHMARKS.md: max_iter 10 costs ~60% of the default's time for ~2x its
# normal error);
# the BTF by rendering the recovered height, albedo and lobe (no held-out selection, no block
# search), k 2 and blocks 8/4 if a method that copies is chosen on the command line.
# btftorch preset=fast; a setting on the command line still wins (preset=fast dataset.size=[96,96]).
# Measured on the whole suite (BENCHMARKS.md, evaluation suite): median 18 s a job, 0.29x
# balanced's time, BTF PSNR -3.1 dB against balanced (median; -8.6 to +0.5 over the entries).
solver:
  levels: 1
  stages: 2
  max_iter: 10
btfsynth:
  method: render
  k: 2
  block_sizes: [8, 4]
suite:
  preset: fast
