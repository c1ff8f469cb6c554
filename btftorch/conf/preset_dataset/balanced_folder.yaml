# The resolution of preset balanced for dataset=folder (placed at dataset by preset/balanced.yaml):
# captured photos averaged 4 x 4 (about the texels of a 128 x 128 synthetic job; an RTI capture of 487 x 439 becomes 121 x 109).
downsample: 4
