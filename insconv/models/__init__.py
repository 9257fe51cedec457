"""Networks (plain nn.Modules): sparse UNet backbone and segmentation heads."""

from insconv.models.batchnorm_stats import average_running_statistics, recalibrate_batchnorm
from insconv.models.segmentation import NET_CONFIG_KEYS, Heads, InsConvNet, SegmentationOutput
from insconv.models.unet import ResidualBlock, SparseUNet, UNetLevel

__all__ = ["NET_CONFIG_KEYS", "Heads", "InsConvNet", "ResidualBlock", "SegmentationOutput", "SparseUNet", "UNetLevel",
           "average_running_statistics", "recalibrate_batchnorm"]
