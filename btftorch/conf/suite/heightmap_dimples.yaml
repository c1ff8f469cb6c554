# @package _global_
# Suite entry heightmap_dimples: a height map given as a file (dataset=heightmap). The file,
# dimples_64.exr beside this config (64 x 64 texels, 4 texels peak to peak, tiles), is made
# deterministically by scripts/make_suite_heightmap.py; the albedo is uniform.
defaults:
  - override /dataset: heightmap
  - override /solver: hfs
dataset:
  height: ${btf_conf:suite/dimples_64.exr}
  albedo: null
  isotropic: true
  brdf:
    specular: 0.15
    roughness: 0.3
  noise: 0.0
stages: [dataset, hfs, heightsynth, btfsynth]
suite:
  entry: heightmap_dimples
  family: dimples
  variant: heightmap
  note: "height map from a file: offset rows of spherical dimples on a ripple (64 x 64)"
