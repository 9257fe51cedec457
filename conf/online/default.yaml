# Online pipeline settings (insconv.online.pipeline). Paper values: theta 0.4, alpha 0.65,
# a full refresh every 100 frames; where our default differs the comment gives the paper's value.
# methods: full | frustum | blocks | ins | ins_np | exact, incremental ones with '+unc' for
# uncertainty-guided input selection. Several methods run one after another on the same data.
methods: [ins_np+unc]

pipeline:
  theta: 0.4                   # uncertainty threshold of the input selection
  surround_pixel_margin: 0.25  # frustum enlargement (image fraction) for adding uncertain voxels
  surround_depth_margin: 0.5   # ... and in depth (m)
  context_radius: 2            # ins / ins_np: voxels within k voxels of the input join it (0 = paper)
  coarse_from: 1               # ins / ins_np: UNet levels >= this run only every coarse_every steps
  coarse_every: 4              #   (null or 1: every step, the paper; docs/ONLINE.md)
  refresh_every: 100           # full forward every N frames (0 = never)
  use_refresh_outputs: false   # paper: refresh outputs only reset the caches
  block_size: 16               # 'blocks' baseline block edge (voxels)
  force_majority: true         # majority label within each instance
  drift_every: 0               # error vs a full forward every k frames (0: only around refreshes)
  drift_around_refresh: true
  image2d_threshold: 0.05      # image2d input: mean class-probability change that makes a voxel 'changed'
  image2d_pixels: all          # image2d input: all (the 2D network on the whole frame) | new (only pixels of
                               # new / changed voxels, exact on their receptive field)

features: null                 # network input features, as in training (color, tsdf, image2d); null: the
                               # artifact's (an exported artifact records them), else [color]
image2d: null                  # the 2D network of the image2d input, as in training (data.image2d):
                               # {_target_: insconv.lit.checkpoint.image_features, checkpoint: <2D ckpt>};
                               # null: the one the artifact carries (export takes it along)

reconstruction:
  _target_: insconv.data.recon.tsdf.ReconstructionConfig
  voxel_size: 0.05
  block_resolution: 8
  trunc_voxels: 4.0
  depth_min: 0.1
  depth_max: 4.0
  surface_band: 1.0
  min_weight: 1.0
  color_threshold: 4.0         # colour change (0..255) below which a voxel is not 'changed'
  tsdf_threshold: 0.1          # normalised TSDF change below which a voxel is not 'changed'

clustering:
  _target_: insconv.online.clustering.InstanceClusterer
  embed_threshold: 0.5
  min_size: 20
  connectivity: 26

instance_fusion:
  _target_: insconv.online.instance_fusion.InstanceFusion
  alpha: 0.65
  overlap_norm: current
  merge_ratio: 0.5
  release_unassigned: false   # paper: true (a voxel updated outside every current instance leaves its own)
  min_instance_size: 1
  contact_radius: 1           # paper: null (any instance may match); k: only those owning a voxel within k voxels
  merge_adjacent: true        # paper: false; with contact_radius: instances within it join a target (same label, close mean)

semantic_fusion:
  _target_: insconv.online.semantic_fusion.SemanticFusion
  mode: average
  max_weight: null

eval:
  labels: true                 # ground truth from the labelled mesh (false: unlabelled scans)
  every: 10                    # per-frame metrics every k frames (0 = final scene only)
  min_region_size: 10          # smallest evaluated instance (voxels)

outputs:
  progress: true
  save_every: 0                # per-frame prediction files every k frames (0 = never)
  ply: true                    # coloured PLY of the final scene (semantic and instance)
  submission: false            # ScanNet benchmark files (needs the scene meshes)

ablation:                      # mode=ablation: paper Tables 4-7 on the synthetic val set
  split: val
  scenes: null
  max_frames: null
  frame_step: 1
  seeds: null                  # training seeds, e.g. [42,43,44]: '{seed}' in artifact= / checkpoint= and in
                               #   no_consistency's path is filled with each; tables give mean +- std over them
  results: docs/RESULTS.md
  note: null                   # a line for the results header (e.g. how the models were trained)
  no_consistency:              # Table 6: the model trained without the consistency loss
    artifact: null
    checkpoint: null
    model: null
