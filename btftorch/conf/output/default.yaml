defaults:
  - output_schema
  - _self_
sample_ext: exr
