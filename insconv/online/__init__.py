"""Online segmentation: per-frame pipeline, input selection, clustering, instance and semantic fusion."""
