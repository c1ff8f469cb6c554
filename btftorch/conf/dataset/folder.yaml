# Captured samples: a folder in any form of CONVENTIONS.md (manifest.json, angle-named
# files, or RTI images with a .lp file). Example: btftorch dataset=folder dataset.path=DIR
defaults:
  - folder_schema
  - _self_
path: ???
mask: null
# average each downsample x downsample block of texels into one (presets set it: a quick look
# at a large capture)
downsample: 1
