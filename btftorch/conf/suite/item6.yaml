# @package _global_
# Suite entry item6: a real RTI capture (a canvas painting with cracks, 321 x 321, 48 lights;
# fixed camera). No ground truth: 8 captures are held out of every stage and the BTF's
# prediction of them is the job's accuracy. The folder is looked up under $BTFTORCH_DATA
# (default ./data, relative to the folder you run in); when it is absent the job is
# listed as a skip with the note below, not a failed sweep.
defaults:
  - override /dataset: folder
dataset:
  path: ${oc.env:BTFTORCH_DATA,data}/rti/item6
  mask: null
  isotropic: true
  # kept out of every stage and predicted by the BTF: the job's held-out PSNR
  holdout: 8
# One fixed view: recognised as a captured object (dataset.capture=auto), so the solver is
# per-pixel photometric stereo with a free boundary and references are not rotated.
stages: [dataset, hfs, heightsynth, btfsynth]
suite:
  entry: item6
  family: item6
  variant: capture
  note: "real RTI capture (canvas painting with cracks: 321 x 321, 48 lights); needs $BTFTORCH_DATA/rti/item6 (default ./data)"
  requires: ["${dataset.path}"]
