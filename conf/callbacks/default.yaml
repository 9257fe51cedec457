defaults:
  - model_checkpoint
  - lr_monitor
  - progress_bar
  - _self_

# best checkpoint by val mIoU (first ModelCheckpoint: train() validates trainer's best path)
model_checkpoint:
  dirpath: ${paths.output_dir}/checkpoints
  filename: "epoch_{epoch:03d}"
  monitor: val/miou
  mode: max
  save_last: false
  auto_insert_metric_name: false
# last.ckpt after every epoch, for ckpt_path=last (Lightning >= 2.5 refreshes save_last only
# when the monitored checkpoint improves)
last_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: last
  monitor: null
  save_top_k: 1
  every_n_epochs: 1
  save_on_train_epoch_end: true
  enable_version_counter: false
# a log line per validation, metrics_history.csv and learning_curves.png in the run directory
learning_curves:
  _target_: insconv.lit.callbacks.LearningCurves
  dirpath: ${paths.output_dir}
