# @package _global_
# Suite entry item1: a real RTI capture (a painted wooden door, 487 x 439, 60 lights;
# fixed camera). No ground truth: 8 captures are held out of every stage and the BTF's
# prediction of them is the job's accuracy. The folder is looked up under $BTFTORCH_DATA
# (default ./data, relative to the folder you run in); when it is absent the job is
# listed as a skip with the note below, not a failed sweep.
defaults:
  - override /dataset: folder
dataset:
  path: ${oc.env:BTFTORCH_DATA,data}/rti/item1
  mask: null
  isotropic: true
  # kept out of every stage and predicted by the BTF: the job's held-out PSNR
  holdout: 8
# One fixed view: recognised as a captured object (dataset.capture=auto), so the solver is
# per-pixel photometric stereo with a free boundary and references are not rotated.
stages: [dataset, hfs, heightsynth, btfsynth]
suite:
  entry: item1
  family: item1
  variant: capture
  note: "real RTI capture (wooden door, painted: 487 x 439, 60 lights); needs $BTFTORCH_DATA/rti/item1 (default ./data)"
  requires: ["${dataset.path}"]
