# Height from shading: the height map itself is the unknown (Leclerc & Bobick), with
# shadow and highlight samples down-weighted and smoothing relaxed at intensity edges.
defaults:
  - solver_schema
  - _self_
method: hfs
init: baseline
# fit: a global GGX lobe joins the model (written to metrics.json as brdf); off: Lambert only
specular: fit
# Real sizes (issue 20): images with a side above fine_schedule_above_texels (0: none) get
# the full schedule (start choice included) on their pyramid level of at most
# full_schedule_texels a side; each finer level starts from the baseline start there plus the
# upsampled correction and runs fine_stages x fine_max_iter L-BFGS iterations (lobe kept,
# cast shadows upsampled, hits marched at each stage). Off by default (0): at 512 x 512 from
# 16 oblique samples 2 x 20 iterations take 111-129 CPU s for 2.15 deg mean normal error, the full
# schedule 915 s for 1.37 deg (BENCHMARKS.md, issue 20); 256 turns it on above 256 x 256.
fine_schedule_above_texels: 0
full_schedule_texels: 128
fine_stages: 2
fine_max_iter: 20
