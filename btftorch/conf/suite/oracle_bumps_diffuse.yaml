# @package _global_
# Suite entry oracle_bumps_diffuse: smooth bumps, rendered by an independent truth, Mitsuba 3 path
# tracing with interreflection (btftorch.oracle; needs btftorch[oracle], else the job is a
# recorded skip): Lambertian, per-feature albedo. The samples and the ground-truth BTF come from Mitsuba; the
# method still fits its own model. 64 spp a pixel: two seeds agree to about 61 dB on bumps.
defaults:
  - override /dataset: synthetic
  - override /solver: hfs
dataset:
  family: bumps
  isotropic: true
  albedo: per_feature
  renderer: mitsuba
  spp: 64
  interreflection: true
  brdf:
    specular: 0.0
    roughness: 0.3
  noise: 0.0
stages: [dataset, hfs, btfsynth]
suite:
  entry: oracle_bumps_diffuse
  family: bumps
  variant: oracle_diffuse
  note: "smooth bumps; truth by Mitsuba 3 with interreflection (Lambertian); needs btftorch[oracle]"
