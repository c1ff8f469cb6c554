# Robust per-pixel photometric stereo: each pixel's normal and albedo by least squares on its
# samples less its `trim` share of darkest (shadows) and of brightest (highlights), integrated
# to a height (free boundary in the mask on an object, Frankot-Chellappa on a tile). The
# normals written (hfs/normals.exr) are the per-pixel ones.
defaults:
  - hfs
  - _self_
method: photometric
trim: 0.2
