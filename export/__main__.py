"""``python -m export [overrides]``: same as ``python export/export.py``."""

from export.export import main

if __name__ == "__main__":
    main()
