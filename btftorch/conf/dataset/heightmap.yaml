# Your own surface: height.exr (texels, channel Y) and optional albedo.exr (RGB).
# Example: btftorch dataset=heightmap dataset.height=/path/height.exr
defaults:
  - heightmap_schema
  - _self_
height: ???
albedo: null
