# The resolution of preset best for dataset=synthetic (placed at dataset by preset/best.yaml).
# Datasets without a size (heightmap: the file's) have no file here; folder: preset_dataset/*_folder.
size: [128, 128]
