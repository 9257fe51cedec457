"""Export a trained network to a validated incremental artifact (config: conf/export.yaml).

    python export/export.py ckpt=<Lightning checkpoint or state dict> [out_dir=...] [export=quick]
    python -m export ckpt=...

Thin entry: composes the config and calls :func:`insconv.tasks.export.export`; a failed
export (bad input, exact mode off the tolerance) prints the reason and exits with status 1.
"""

import os
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("INSCONV_ROOT", str(ROOT))


# an absolute config path works both as a script and under ``python -m export``
@hydra.main(version_base="1.3", config_path=str(ROOT / "conf"), config_name="export")
def main(cfg: DictConfig) -> None:
    from insconv.tasks.export import ExportError, export

    try:
        result = export(cfg)
    except (ExportError, ValueError) as e:
        print(f"export failed: {e}", file=sys.stderr)
        sys.exit(1)
    print(f"exported {result['out_dir']}: {result['verdict']}")


if __name__ == "__main__":
    main()
