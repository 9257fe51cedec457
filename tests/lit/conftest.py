"""Fixtures of the lit tests, shared with the other training-stack tests (see trainkit)."""

from trainkit import one_thread, tiny_cache_dir  # noqa: F401
