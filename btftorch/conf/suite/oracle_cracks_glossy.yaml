# @package _global_
# Suite entry oracle_cracks_glossy: narrow deep cracks, rendered by an independent truth, Mitsuba 3 path
# tracing with interreflection (btftorch.oracle; needs btftorch[oracle], else the job is a
# recorded skip): Mitsuba's roughplastic (GGX alpha 0.25, uniform albedo). The samples and the ground-truth BTF come from Mitsuba; the
# method still fits its own model. 64 spp a pixel: two seeds agree to about 61 dB on bumps.
defaults:
  - override /dataset: synthetic
  - override /solver: hfs
dataset:
  family: cracks
  isotropic: true
  albedo: uniform
  renderer: mitsuba
  spp: 64
  interreflection: true
  brdf:
    specular: 0.4
    roughness: 0.25
  noise: 0.0
stages: [dataset, hfs, btfsynth]
suite:
  entry: oracle_cracks_glossy
  family: cracks
  variant: oracle_glossy
  note: "narrow deep cracks; truth by Mitsuba 3 with interreflection (roughplastic); needs btftorch[oracle]"
