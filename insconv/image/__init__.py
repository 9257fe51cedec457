"""The 2D branch: an image segmentation network and the projection of its per-pixel outputs
onto the voxels the pixels hit, aggregated over views (the Semantic Projection block)."""

from insconv.image.network import ImageSegNet
from insconv.image.projection import ViewAggregate, backproject_pixels

__all__ = ["ImageSegNet", "ViewAggregate", "backproject_pixels"]
