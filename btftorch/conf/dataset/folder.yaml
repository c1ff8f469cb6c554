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
# captures kept out of every stage (evenly spread over the folder's order); the btfsynth stage
# predicts them and reports that as its accuracy, the held-out figure real data can have
holdout: 0
