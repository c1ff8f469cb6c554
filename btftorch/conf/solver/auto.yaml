# The default: the method measured best for the capture (BENCHMARKS.md, real captures):
# robust per-pixel photometric stereo on an object capture (one fixed view: DiLiGenT, RTI),
# height from shading on a rectified tile (the suite's materials). metrics.json records the
# method used (stages.hfs.method).
defaults:
  - hfs
  - _self_
method: auto
