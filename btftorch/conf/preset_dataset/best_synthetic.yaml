# The resolution of preset best for dataset=synthetic (placed at dataset by preset/best.yaml).
# Datasets without a size (heightmap: the file's; folder: the photos') have no file here.
size: [256, 256]
