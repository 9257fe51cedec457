# Export a trained network to an incremental-inference artifact validated against full propagation.
#   python -m export ckpt=logs/train/runs/<run>/checkpoints/last.ckpt [out_dir=artifacts/m32]
#   python export/export.py ckpt=weights.safetensors model=m32      # plain state dict (+ model config)
#   python -m export ckpt=... export=quick                          # small, fast validation
# Writes out_dir/{format.json, config.json, weights.safetensors, neighbour_propagation.safetensors,
# validation.json, validation.md, validation_error.png} (+ image2d_network.safetensors with the image2d input);
# load with insconv.incremental.load(out_dir) (+ insconv.image.scene_features.load_image_features(out_dir)).
# Exits non-zero (and writes nothing) when exact mode differs from full by more than export.exact_atol.
defaults:
  - _self_
  - export: default
  - model: null            # model=<conf/model entry>; otherwise from the checkpoint / inferred
  - paths: default
  - hydra: default

task_name: export
ckpt: ???                  # Lightning checkpoint (state_dict "net.*" + hyper_parameters) or a state dict (.pt/.pth/.safetensors)
net_prefix: net.           # prefix of the network's parameters in a Lightning checkpoint
out_dir: ${paths.root_dir}/artifacts/insconv_incremental
overwrite: false           # replace an existing out_dir (atomically)
device: cpu                # cpu | cuda (validation and calibration run there)
dtype: float32             # float32 | float64 (artifact dtype; the exact tolerance is for this dtype)
seed: 0
threads: null
image2d:                   # the 2D network of the image2d input (color + image2d: 44 channels); the artifact carries it
  checkpoint: null         # default: the one the 3D checkpoint records (trained with data.image2d); must be that one
  fill_radius: null        # default: as recorded
  frame_step: null         # default: as recorded
