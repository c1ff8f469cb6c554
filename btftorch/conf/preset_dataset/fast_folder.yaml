# The resolution of preset fast for dataset=folder (placed at dataset by preset/fast.yaml):
# captured photos averaged 8 x 8 (a quick look; an RTI capture of 487 x 439 becomes 60 x 54).
downsample: 8
