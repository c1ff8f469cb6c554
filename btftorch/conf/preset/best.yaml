# @package _global_
# Preset best: accuracy first, at several times the default job's time. 256 x 256 synthetic
# surfaces; 3 continuation stages of up to 80 L-BFGS iterations (BENCHMARKS.md: 0.16 against
# 0.18 deg at 1.4x the time; more pyramid levels were measured worse from the baseline start,
# so levels stays 1); btfsynth.method=auto on 6 held-out samples, k 4, blocks 32/16/8/4.
solver:
  levels: 1
  stages: 3
  max_iter: 80
btfsynth:
  method: auto
  holdout: 6
  k: 4
  block_sizes: [32, 16, 8, 4]
suite:
  preset: best
