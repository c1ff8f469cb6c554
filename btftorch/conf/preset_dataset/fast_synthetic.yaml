# The resolution of preset fast for dataset=synthetic (placed at dataset by preset/fast.yaml).
# Datasets without a size (heightmap: the file's; folder: the photos') have no file here.
size: [64, 64]
