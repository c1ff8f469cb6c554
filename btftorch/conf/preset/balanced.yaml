# @package _global_
# Preset balanced: the defaults, stated together (128 x 128; height from shading from the
# baseline start, 3 continuation stages of 40 L-BFGS iterations; btfsynth.method=auto picks
# the best of block copying, blend and render on 4 held-out samples; k 3, blocks 16/8/4).
# Measured on the whole suite (BENCHMARKS.md, evaluation suite): median 77 s a job, on its
# entry's Pareto front on 18 of 23 entries (fast beats it on the smooth bumps and item6).
solver:
  levels: 1
  stages: 3
  max_iter: 40
btfsynth:
  method: auto
  holdout: 4
  k: 3
  block_sizes: [16, 8, 4]
suite:
  preset: balanced
