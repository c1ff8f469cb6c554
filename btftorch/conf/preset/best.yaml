# @package _global_
# Preset best: accuracy first, at about 1.2x the balanced job's time. The resolution stays
# balanced's (128 x 128 synthetic surfaces; a capture averaged 4 x 4): at 256 x 256 the
# height recovery alone took 490 s against balanced's 98 s (BENCHMARKS.md, evaluation
# suite), and the size of the BTF is the job's to choose (dataset.size,
# dataset.downsample), not a quality knob.
# Height from shading in 3 continuation stages of up to 80 L-BFGS iterations (BENCHMARKS.md:
# 0.16 against 0.18 deg at 1.4x the time; more pyramid levels measured worse from the
# baseline start, so levels stays 1); btfsynth.method=auto on 6 held-out samples, k 4,
# blocks 32/16/8/4.
# Measured on the whole suite (BENCHMARKS.md, evaluation suite): median 88 s a job, 1.21x
# balanced's time, BTF PSNR +0.1 dB median, +1.1 mean (-0.9 to +4.5): the gain is on glossy
# entries (+1.3 to +4.5 dB), where the lobe fit needs the extra iterations.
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
