# Height from shading: the height map itself is the unknown (Leclerc & Bobick), with
# shadow and highlight samples down-weighted and smoothing relaxed at intensity edges.
defaults:
  - solver_schema
  - _self_
method: hfs
init: baseline
# fit: a global GGX lobe joins the model (written to metrics.json as brdf); off: Lambert only
specular: fit
