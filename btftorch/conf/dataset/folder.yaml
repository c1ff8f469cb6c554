# Captured samples: a folder in any form of CONVENTIONS.md (manifest.json, angle-named
# files, RTI images with a .lp file, or the DiLiGenT layout). Example:
# btftorch dataset=folder dataset.path=DIR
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
# or: keep this many captures, spread over the light directions by farthest-point selection
# (seeded by lights_seed), and hold out all the others (not with holdout)
lights: null
lights_seed: 0
# object: one fixed view with absolute lights (RTI, DiLiGenT): not periodic, the height's border
# free, references not rotated; tile: a rectified, periodic material sample; auto: object when
# every sample has one view. metrics.json records the kind and why (stages.dataset.capture).
capture: auto
