"""Incremental (INS-Conv) inference of a trained InsConvNet (Sec. 3.1-3.2 of the paper).

- :class:`IncrementalNet`: ``reset`` / ``step`` / ``refresh`` / ``outputs`` /
  ``memory_report`` in three modes (``exact``, ``ins``, ``ins_np``), one code path.
- :mod:`~insconv.incremental.layers`: the INS layer of every UNet layer.
- :mod:`~insconv.incremental.neighbour`: neighbour propagation (Eq. 6-7) and its fitting.
- :func:`load`: an exported artifact -> ready network (imports neither Lightning nor Hydra).
- :mod:`~insconv.incremental.validate` / :mod:`~insconv.incremental.sequences`: validation
  against full propagation on growing-scene sequences (imported on demand).
"""

from insconv.incremental.artifact import FORMAT_VERSION, ArtifactError, load
from insconv.incremental.layers import MODES, UP_RULES
from insconv.incremental.neighbour import NeighbourWeights
from insconv.incremental.network import IncrementalNet, IncrementalOutput

__all__ = ["FORMAT_VERSION", "MODES", "UP_RULES", "ArtifactError", "IncrementalNet", "IncrementalOutput",
           "NeighbourWeights", "load"]
