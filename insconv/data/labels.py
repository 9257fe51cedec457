"""ScanNet-20 label set: class names, NYU40 ids, the benchmark palette, ignore index.

Index ``i`` (0..19) is the ScanNet-20 class; ``SCANNET20_NYU40_IDS[i]`` is its NYU40 id, as in
the ScanNet v2 benchmark. Labels outside the 20 classes are ``IGNORE_INDEX`` (-100).
"""

from __future__ import annotations

import numpy as np

IGNORE_INDEX = -100
NUM_CLASSES = 20

SCANNET20_CLASSES: tuple[str, ...] = (
    "wall",
    "floor",
    "cabinet",
    "bed",
    "chair",
    "sofa",
    "table",
    "door",
    "window",
    "bookshelf",
    "picture",
    "counter",
    "desk",
    "curtain",
    "refrigerator",
    "shower curtain",
    "toilet",
    "sink",
    "bathtub",
    "otherfurniture",
)

SCANNET20_NYU40_IDS: tuple[int, ...] = (
    1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39,
)  # fmt: skip

# The ScanNet benchmark palette (keyed there by NYU40 id), RGB uint8 [20,3].
SCANNET20_COLORS: np.ndarray = np.array(
    [
        (174, 199, 232),  # wall
        (152, 223, 138),  # floor
        (31, 119, 180),  # cabinet
        (255, 187, 120),  # bed
        (188, 189, 34),  # chair
        (140, 86, 75),  # sofa
        (255, 152, 150),  # table
        (214, 39, 40),  # door
        (197, 176, 213),  # window
        (148, 103, 189),  # bookshelf
        (196, 156, 148),  # picture
        (23, 190, 207),  # counter
        (247, 182, 210),  # desk
        (219, 219, 141),  # curtain
        (255, 127, 14),  # refrigerator
        (158, 218, 229),  # shower curtain
        (44, 160, 44),  # toilet
        (112, 128, 144),  # sink
        (227, 119, 194),  # bathtub
        (82, 84, 163),  # otherfurniture
    ],
    dtype=np.uint8,
)
SCANNET20_COLORS.setflags(write=False)

STUFF_CLASSES: tuple[int, ...] = (0, 1)  # wall, floor: no instances
THING_CLASSES: tuple[int, ...] = tuple(range(2, NUM_CLASSES))  # the 18 instance classes

_NYU40_TO_20 = np.full(41, IGNORE_INDEX, dtype=np.int64)
_NYU40_TO_20[list(SCANNET20_NYU40_IDS)] = np.arange(NUM_CLASSES)


def class_index(name: str) -> int:
    """ScanNet-20 index of a class name (case-insensitive, '_' accepted for ' ')."""
    key = name.strip().lower().replace("_", " ")
    try:
        return SCANNET20_CLASSES.index(key)
    except ValueError:
        raise ValueError(
            f"unknown ScanNet-20 class {name!r}; expected one of {', '.join(SCANNET20_CLASSES)}"
        ) from None


def nyu40_to_scannet20(nyu40: np.ndarray) -> np.ndarray:
    """Map NYU40 ids (any int array, 0 = unannotated) to ScanNet-20 indices, others -> -100."""
    ids = np.asarray(nyu40, dtype=np.int64)
    out = np.full(ids.shape, IGNORE_INDEX, dtype=np.int64)
    ok = (ids >= 0) & (ids <= 40)
    out[ok] = _NYU40_TO_20[ids[ok]]
    return out


def scannet20_to_nyu40(labels: np.ndarray) -> np.ndarray:
    """Map ScanNet-20 indices to NYU40 ids; ignore (-100 or out of range) -> 0 (unannotated)."""
    lab = np.asarray(labels, dtype=np.int64)
    out = np.zeros(lab.shape, dtype=np.int64)
    ok = (lab >= 0) & (lab < NUM_CLASSES)
    out[ok] = np.asarray(SCANNET20_NYU40_IDS, dtype=np.int64)[lab[ok]]
    return out


def colorize(labels: np.ndarray, ignore_color: tuple[int, int, int] = (0, 0, 0)) -> np.ndarray:
    """RGB uint8 [..., 3] for ScanNet-20 labels [...]; ignore / out-of-range -> ignore_color."""
    lab = np.asarray(labels, dtype=np.int64)
    out = np.empty(lab.shape + (3,), dtype=np.uint8)
    out[...] = np.asarray(ignore_color, dtype=np.uint8)
    ok = (lab >= 0) & (lab < NUM_CLASSES)
    out[ok] = SCANNET20_COLORS[lab[ok]]
    return out


def instance_colors(ids: np.ndarray) -> np.ndarray:
    """RGB uint8 ``[..., 3]`` per instance id ``[...]``: a hash of the id (the same id keeps its
    colour across frames and files), channels in 64..255; ids <= 0 (no instance) grey."""
    ids = np.asarray(ids, dtype=np.int64)
    h = (ids * 2654435761) & 0xFFFFFFFF
    rgb = np.stack([(h >> 16) & 255, (h >> 8) & 255, h & 255], axis=-1)
    rgb = 64 + (rgb * 191) // 255
    rgb[ids <= 0] = 160
    return rgb.astype(np.uint8)
