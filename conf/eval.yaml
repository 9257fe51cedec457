# Offline evaluation of a training checkpoint: full-scene inference on a split.
#   python eval.py ckpt_path=logs/train/runs/<run>/checkpoints/last.ckpt [split=val]
# Writes metrics.json and metrics.md into the run dir (paths.output_dir).
# Online evaluation (INS-Conv pipeline on RGB-D sequences): python eval.py --config-name online
defaults:
  - _self_
  - data: synthetic
  - paths: default
  - instances: default
  - hydra: default

task_name: eval
seed: 42                 # data.seed (sweep-simulated partial scenes, when no reconstructions are cached)
mode: offline
ckpt_path: ???
split: val               # train | val (the data module's per-scene split)
levels: []               # also evaluate the partial reconstructions at these completeness levels
device: cpu              # cpu | cuda
threads: null
max_scenes: null         # evaluate at most this many scenes
