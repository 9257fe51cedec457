# @package _global_
# Optuna TPE search (pip install 'insconv[sweep]'):  python train.py -m hparams_search=optuna
defaults:
  - override /hydra/sweeper: optuna

optimized_metric: val/miou

hydra:
  mode: MULTIRUN
  sweeper:
    _target_: hydra_plugins.hydra_optuna_sweeper.optuna_sweeper.OptunaSweeper
    storage: null
    study_name: insconv
    n_jobs: 1
    direction: maximize
    n_trials: 20
    sampler:
      _target_: optuna.samplers.TPESampler
      seed: 1234
      n_startup_trials: 6
    params:
      model.optimizer.lr: tag(log, interval(0.0003, 0.01))
      model.optimizer.weight_decay: tag(log, interval(0.00001, 0.001))
      loss.discriminative_weight: interval(0.25, 2.0)
      loss.consistency_weight: interval(0.0, 2.0)
      loss.uncertainty_weight: interval(0.25, 2.0)
      data.num_partial: choice(1, 2, 3)
