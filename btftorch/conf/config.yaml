# btftorch's main config. Packaged with the library (works from a wheel), with its experiments
# (experiment/NAME.yaml, used as +experiment=NAME); a user's own configs go in ./conf of the
# working folder, which the command adds to the search path.
defaults:
  - btftorch_schema
  - dataset: synthetic
  - render: default
  - solver: auto
  - heightsynth: default
  - btfsynth: default
  - scene: default
  - output: default
  - _self_
  # a suite entry (conf/suite: dataset, material, stages; btftorch --multirun suite=a,b) and a
  # preset (fast | balanced | best: resolution, solver and btfsynth settings together); both
  # optional, after _self_ so they override the defaults above (the command line still wins)
  - optional suite: null
  - optional preset: null
  # the preset's resolution, for datasets that have one (conf/preset_dataset/PRESET_DATASET.yaml)
  - optional preset_dataset@dataset: ${preset}_${dataset}

# Configurations of every dense set a stage makes (ground-truth BTF, synthesized BTF):
# ubo81 (81 x 81), ubo81:K (every K-th of those), or a .json / .csv file of
# theta_l, phi_l, theta_v, phi_v rows in degrees.
configs: ubo81:41
# dataset, hfs, heightsynth, btfsynth, scene, in this order. A stage not listed can come from an
# earlier run: from_run=RUN_FOLDER loads its samples/ (with ground_truth/), hfs/ and heightsynth/.
# heightsynth needs heightsynth.exemplar or hfs; btfsynth needs dataset and hfs (mode=synthesize
# also heightsynth).
stages: [dataset, hfs, btfsynth]
from_run: null
# torch threads; 0 keeps torch's default.
threads: 0
# where tensors live: auto (CUDA when torch sees a GPU, else CPU), cpu or cuda; files are read
# and written on the CPU
device: auto
# a run folder whose metrics.json records this same config and inputs (the content of every
# input file), finished, is not run again (a re-run sweep with the same hydra.sweep.dir picks
# up where it stopped); false: always run
resume: true
# a run folder holding another run (another config or other inputs) is refused; true: its
# contents are removed first (Hydra's .hydra/ and log stay, the log emptied)
overwrite: false

hydra:
  callbacks:
    # a multirun ends with a line per failed job and a non-zero exit status when one failed
    sweep_failures:
      _target_: btftorch.app.SweepFailures
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}-${btf_pid:}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
    subdir: ${hydra.job.num}
  job:
    chdir: false
