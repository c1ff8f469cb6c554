# BTF synthesis (stage btfsynth): the captured surface's image at every wanted configuration,
# from the nearest samples (rotated and mirrored for isotropic materials), block-copied where
# they match the gray template rendered from the recovered height map, blended by distance.
defaults:
  - btfsynth_schema
  - _self_

# the wanted configurations, as the top-level `configs` (null: those)
configs: null
# blockcopy (the method) | nearest | blend (weighted warped samples) | render (height + albedo + lobe)
method: blockcopy
k: 3
block_sizes: [16, 8, 4]
# texels a copied block may come from around its own place (null: anywhere)
search_radius: 16
# meanstd | histogram | none: how the gray reference is matched to the template
align: meanstd
# warn when a wanted configuration has no sample within this distance
max_distance: 0.5
# templates rendered together
batch: 8
