"""ScanNet ``.sens`` streams (SensReader's SensorData format, version 4) read frame by frame.

Layout (little-endian): ``uint32`` version, ``uint64`` name length + name, four float32 4x4
matrices (colour intrinsic / extrinsic, depth intrinsic / extrinsic), ``int32`` colour and depth
compression, ``uint32`` colour width, height, depth width, height, ``float32`` depth shift,
``uint64`` frame count, then per frame: float32 4x4 camera-to-world, ``uint64`` colour and
depth timestamps, ``uint64`` colour and depth byte counts, the colour bytes, the depth bytes.

Opening a file reads its header and then only the 96-byte header of every frame, seeking past
the image data, so a multi-GB stream is indexed without being held; each frame's images are read
and decoded when it is asked for.
"""

from __future__ import annotations

import io
import struct
import zlib
from pathlib import Path

import numpy as np
from PIL import Image

from insconv.data.datasets.images import resize_image
from insconv.data.scene import Frame, FrameSequence, check_frame, check_intrinsic, check_pose

SENS_VERSION = 4
COLOR_COMPRESSION = {0: "raw", 1: "png", 2: "jpeg"}
DEPTH_COMPRESSION = {0: "raw_ushort", 1: "zlib_ushort"}
_FRAME_HEADER = struct.Struct("<16f4Q")  # pose, colour / depth timestamps, colour / depth bytes


class SensFrames(FrameSequence):
    """Posed RGB-D frames of one ``.sens`` file (frame id = position in the stream, as ScanNet's
    exporter numbers its files). Colour is resampled to the depth size; the intrinsic is the
    depth intrinsic; depth is divided by the header's depth shift (units per metre).

    Args:
        path: the ``<scene>.sens`` file.
        frame_step: keep every k-th frame of the stream.
        max_frames: keep at most this many (after the step).

    A non-finite pose (real ScanNet has some) raises ValueError naming the frame when read, so
    the readers of a sequence skip that frame and count it.
    """

    def __init__(self, path: str | Path, frame_step: int = 1, max_frames: int | None = None) -> None:
        self.path = Path(path)
        if frame_step < 1:
            raise ValueError(f"SensFrames {self.path}: argument 'frame_step' must be >= 1")
        if not self.path.is_file():
            raise ValueError(f"{self.path}: missing file")
        self.name = self.path.stem
        size = self.path.stat().st_size
        with open(self.path, "rb") as f:
            self._read_header(f)
            offsets, poses = [], []
            for i in range(self.num_frames):
                head = f.read(_FRAME_HEADER.size)
                if len(head) < _FRAME_HEADER.size:
                    raise ValueError(f"{self.path}: truncated at frame {i} of {self.num_frames} (field 'frame header')")
                *pose, _, _, color_bytes, depth_bytes = _FRAME_HEADER.unpack(head)
                start = f.tell()
                if start + color_bytes + depth_bytes > size:
                    raise ValueError(f"{self.path}: truncated at frame {i} of {self.num_frames} (field 'frame data')")
                offsets.append((start, color_bytes, depth_bytes))
                poses.append(np.asarray(pose, np.float64).reshape(4, 4))
                f.seek(color_bytes + depth_bytes, io.SEEK_CUR)
        ids = list(range(self.num_frames))[::frame_step]
        if max_frames is not None:
            ids = ids[:max_frames]
        self.ids = ids
        self._offsets = offsets
        self._poses = poses

    def _read_header(self, f) -> None:
        def take(fmt: str, field: str):
            s = struct.Struct("<" + fmt)
            raw = f.read(s.size)
            if len(raw) < s.size:
                raise ValueError(f"{self.path}: truncated header (field '{field}')")
            out = s.unpack(raw)
            return out if len(out) > 1 else out[0]

        version = take("I", "version")
        if version != SENS_VERSION:
            raise ValueError(f"{self.path}: field 'version' is {version}, only version {SENS_VERSION} is supported")
        name_len = take("Q", "sensor name length")
        if name_len > 1 << 16:
            raise ValueError(f"{self.path}: field 'sensor name length' is {name_len} (not a .sens header)")
        self.sensor_name = f.read(name_len).decode("utf-8", "replace")
        mats = {}
        for field in ("intrinsic_color", "extrinsic_color", "intrinsic_depth", "extrinsic_depth"):
            mats[field] = np.asarray(take("16f", field), np.float64).reshape(4, 4)
        color_c, depth_c = take("i", "color compression"), take("i", "depth compression")
        if color_c not in COLOR_COMPRESSION:
            raise ValueError(f"{self.path}: field 'color compression' is {color_c}, supported: {COLOR_COMPRESSION}")
        if depth_c not in DEPTH_COMPRESSION:
            raise ValueError(f"{self.path}: field 'depth compression' is {depth_c}, supported: {DEPTH_COMPRESSION}")
        self.color_compression, self.depth_compression = COLOR_COMPRESSION[color_c], DEPTH_COMPRESSION[depth_c]
        self.color_width, self.color_height, self.width, self.height = take("4I", "image sizes")
        self.depth_shift = float(take("f", "depth shift"))
        if not self.depth_shift > 0:
            raise ValueError(f"{self.path}: field 'depth shift' must be > 0, got {self.depth_shift}")
        self.num_frames = take("Q", "frame count")
        self.intrinsic = check_intrinsic(mats["intrinsic_depth"], f"{self.path} (intrinsic_depth)")

    def __len__(self) -> int:
        return len(self.ids)

    def frame_id(self, i: int) -> int:
        """The stream position (file id) of sequence frame ``i``."""
        return self.ids[self._index(i)]

    def pose(self, i: int) -> np.ndarray:
        fid = self.frame_id(i)
        return check_pose(self._poses[fid], f"{self.path} frame {fid}")

    def frame(self, i: int) -> Frame:
        fid = self.frame_id(i)
        where = f"{self.path} frame {fid}"
        start, color_bytes, depth_bytes = self._offsets[fid]
        with open(self.path, "rb") as f:
            f.seek(start)
            color_raw, depth_raw = f.read(color_bytes), f.read(depth_bytes)
        color = self._decode_color(color_raw, where)
        depth = self._decode_depth(depth_raw, where)
        color = resize_image(color, self.width, self.height, Image.BILINEAR)
        return check_frame(Frame(color, depth), self.width, self.height, where)

    def _decode_color(self, raw: bytes, where: str) -> np.ndarray:
        if self.color_compression == "raw":
            if len(raw) != self.color_width * self.color_height * 3:
                raise ValueError(f"{where}: field 'color' has {len(raw)} bytes, expected "
                                 f"{self.color_width}x{self.color_height}x3")  # fmt: skip
            return np.frombuffer(raw, np.uint8).reshape(self.color_height, self.color_width, 3).copy()
        try:
            with Image.open(io.BytesIO(raw)) as im:
                a = np.array(im.convert("RGB"))
        except (OSError, SyntaxError, ValueError) as e:
            raise ValueError(f"{where}: field 'color' is not a readable {self.color_compression} image ({e})") from None
        return a

    def _decode_depth(self, raw: bytes, where: str) -> np.ndarray:
        if self.depth_compression == "zlib_ushort":
            try:
                raw = zlib.decompress(raw)
            except zlib.error as e:
                raise ValueError(f"{where}: field 'depth' is not zlib data ({e})") from None
        if len(raw) != self.width * self.height * 2:
            raise ValueError(f"{where}: field 'depth' has {len(raw)} bytes, expected {self.width}x{self.height} uint16")
        d = np.frombuffer(raw, "<u2").reshape(self.height, self.width)
        return d.astype(np.float32) / np.float32(self.depth_shift)
