"""Helpers the bench/ scripts share (``python bench/<script>.py`` puts bench/ on the path):
:mod:`benchkit.room` (the engine / training reference room), :mod:`benchkit.online_room` (the
online benchmarks' room and pipelines), :mod:`benchkit.floors` (the machine's timing floors)."""
