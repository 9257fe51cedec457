"""Export entry point package: ``python -m export ckpt=...`` (see ``export/export.py``)."""
