# Online semantic + instance segmentation of RGB-D sequences (INS-Conv Sec. 3.4) and the
# paper's ablations (insconv.tasks.online.run). Run:
#   python eval.py --config-name online artifact=artifacts/m32 online.methods='[ins_np+unc,full]'
#   python eval.py --config-name online mode=ablation artifact=artifacts/m32 \
#       online.ablation.no_consistency.artifact=artifacts/m32_no_consistency
#   (over seeds: 'artifact=artifacts/m32_s${seed}' ... 'online.ablation.seeds=[42,43,44]'; bash bench/results.sh)
# (python -m insconv.tasks.online ... is the same without eval.py.)
defaults:
  - online: default
  - model: null       # model=small / m32 / m64: that training config's network with random weights
  - _self_

mode: online          # online | ablation
seed: 0
device: cpu           # cpu | cuda
threads: null         # torch CPU threads (null: torch default)
# The network, first one set wins:
artifact: null        # exported incremental artifact (insconv.incremental.load); all methods
checkpoint: null      # training checkpoint (converted; no fitted neighbour-propagation weights)
# model (defaults above): a training model config, or +model._target_=insconv.models.InsConvNet
# +model.m=... : random weights, mechanics only
data:
  root: ${oc.env:INSCONV_ROOT,.}/data/synthetic  # ScanNet v2 layout (real ScanNet or our synthetic rooms)
  split: val
  scenes: null          # list of scene names (default: the whole split)
  frame_step: 1
  max_frames: null
  label_tolerance: 0.1  # m, voxel-to-mesh distance for ground-truth label transfer
out_dir: null          # default: the Hydra run dir below (outputs/online/<time> otherwise)

hydra:
  run:
    dir: ${oc.env:INSCONV_ROOT,.}/outputs/online/${now:%Y-%m-%d_%H-%M-%S}
  output_subdir: null
  job:
    chdir: false
