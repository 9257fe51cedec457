defaults:
  - default

accelerator: gpu
devices: 1
precision: 32-true        # bf16-mixed also works (the engine autocasts its GEMMs)
