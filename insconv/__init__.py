"""insconv: incremental sparse convolution (INS-Conv) for online 3D semantic and instance segmentation."""

__version__ = "0.1.0"
