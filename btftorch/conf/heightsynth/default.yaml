# Height-map synthesis (stage heightsynth): a new height map with the exemplar's statistics,
# by non-parametric sampling (Efros & Leung), coarse to fine with k-coherent candidates.
defaults:
  - heightsynth_schema
  - _self_

# A height file (EXR, texels); null: the height the hfs stage recovered (its albedo joins).
exemplar: null
size: [256, 256]
# fast | exhaustive (the Efros-Leung reference: every exemplar neighbourhood is compared)
method: fast
patch: 5
epsilon: 0.1
# null: as many as the exemplar and patch allow
levels: null
passes: 2
candidates: 2
random_candidates: 2
jitter: 0.5
# the output tiles without seams
periodic: true
# synthesise the recovered albedo with the height (from the same sources)
albedo: true
seed: 0
