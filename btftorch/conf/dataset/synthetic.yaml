# The embedded default material: raised stones with per-stone albedo, rendered with
# shadows and occlusion. family: bumps | stones | weave | grooves | cracks.
defaults:
  - synthetic_schema
  - _self_
family: stones
size: [128, 128]
seed: 0
albedo: per_feature
brdf:
  specular: 0.15
  roughness: 0.3
noise: 0.0
samples:
  kind: random
  count: 24
  seed: 0
  max_theta_l: 75
  max_theta_v: 60
  # each sample records its light this many degrees off the true one (a calibration error)
  calibration_deg: 0.0
