# Training entry point: python train.py [overrides]
# With no arguments: builds the embedded synthetic set if absent (data/synthetic) and trains the
# small model on CPU (the main job, README). Examples:
#   python train.py experiment=synthetic_m32 trainer=gpu
#   python train.py ckpt_path=last hydra.run.dir=logs/train/runs/<run>     # resume a run
#   python train.py -m model.m=16,32 loss.consistency_weight=0,1          # 4-job sweep
#   python train.py -m hparams_search=optuna                               # Optuna (extra: sweep)
#   python train.py -m hydra/launcher=slurm ...                            # SLURM (extra: slurm)
defaults:
  - _self_
  - data: synthetic
  - model: small
  - loss: default
  - callbacks: default
  - logger: wandb
  - trainer: cpu
  - paths: default
  - instances: default
  - hydra: default
  - experiment: null
  - hparams_search: null
  - debug: null

task_name: train
tags: [dev]
seed: 42
threads: 1               # torch CPU threads per process (null: torch's default). 1 because
                         # multi-threaded sparse gather/scatter collapses under CPU contention
train: true
validate_best: true      # after fit: validate the best checkpoint, its metrics go into the result
ckpt_path: null          # resume: 'last' (the run dir's checkpoints/last.ckpt) or a path
optimized_metric: val/miou   # what train() returns (sweeps maximise it)
