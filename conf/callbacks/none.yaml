# no callbacks (no checkpoints either)
