# The resolution of preset fast for dataset=synthetic (placed at dataset by preset/fast.yaml).
# Datasets without a size (heightmap: the file's) have no file here; folder: preset_dataset/*_folder.
size: [64, 64]
