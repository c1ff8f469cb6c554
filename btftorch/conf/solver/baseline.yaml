# What a user would pick instead: least-squares photometric stereo normals (Woodham),
# integrated to a height map by Frankot-Chellappa.
defaults:
  - solver_schema
  - _self_
method: baseline
