# The resolution of preset best for dataset=folder (placed at dataset by preset/best.yaml):
# captured photos averaged 4 x 4 (as balanced: best spends its time on the solver and the block search; an RTI capture of 487 x 439 becomes 121 x 109).
downsample: 4
