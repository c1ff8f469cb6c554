# The resolution of preset balanced for dataset=synthetic (placed at dataset by preset/balanced.yaml).
# Datasets without a size (heightmap: the file's; folder: the photos') have no file here.
size: [128, 128]
