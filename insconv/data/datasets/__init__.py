"""On-disk formats and readers: PLY, images, the ScanNet v2 layout (reader, writer, ``.sens``
streams, preprocessing into the scene cache) and SceneNN."""
