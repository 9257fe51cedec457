# Calibration (neighbour propagation) and validation of the export.
# Sources: reconstructed = a synthetic furnished room rendered along a handheld trajectory and
# integrated by the TSDF reconstructor (per-frame change sets; needs open3d); room = procedural
# box room seen by a turning camera (colour running averages); growth = growing subsets of a
# procedural room plus random feature changes.
mode: ins_np               # default mode of the loaded network: exact | ins | ins_np
up_rule: restrict          # transposed-conv output set in ins modes: restrict | siblings
exact_atol: 1.0e-4         # max |exact - full| of last-layer features over all frames and sites
calibration:
  source: reconstructed
  sequences: 1
  frames: 12
  frame_step: 2            # integrated frames per change set (reconstructed)
  voxel_size: 0.05
  seed: 100
  targets: exact           # exact: exact-mode frame-to-frame residuals | on_policy: exact minus cached inputs
  rounds: 2                # on_policy rounds
  max_sites: 2000          # unchanged sites kept per layer and frame
  steps: 200               # Adam steps fitting l
  lr: 0.05
validation:
  source: reconstructed
  sequences: 2
  frames: 12
  frame_step: 2
  voxel_size: 0.05
  seed: 0
  refresh_every: null      # full refresh of the approximate modes every N frames
