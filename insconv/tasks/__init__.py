"""Task functions called by the thin entry points (train.py, eval.py, export/)."""
