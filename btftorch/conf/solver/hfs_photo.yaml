# Height from shading for real photographs (solver=hfs_photo): real lights, cameras and
# materials leave many samples off the model, and the default outlier handling (weights
# 0.02) then throws away too much. Looser classes and milder weights; measured in
# BENCHMARKS.md (RTI captures: better than the default on both, better than the baseline
# on one). On exact synthetic images the default solver=hfs is the more accurate.
defaults:
  - hfs
  - _self_

shadow_ratio: 0.2
highlight_margin: 0.3
shadow_weight: 0.5
highlight_weight: 0.5
