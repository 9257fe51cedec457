"""The plotting backend shared by every PNG the package writes."""

from __future__ import annotations


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend (files only, no display).
    Imported on first use: matplotlib is heavy and only the report writers need it."""
    import matplotlib  # heavy optional import, on first use

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
