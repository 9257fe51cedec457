"""Evaluate INS-Conv: ``python eval.py ckpt_path=<ckpt> [split=val]`` (config: conf/eval.yaml).

Offline: full-scene inference of a training checkpoint (mIoU, mAcc, per-class IoU, AP@25/50).
Online (the per-frame pipeline and the paper's ablations): ``python eval.py --config-name online``.
"""

import os
from pathlib import Path

import hydra
from omegaconf import DictConfig

os.environ.setdefault("INSCONV_ROOT", str(Path(__file__).resolve().parent))


@hydra.main(version_base="1.3", config_path="conf", config_name="eval")
def main(cfg: DictConfig):
    if cfg.get("mode", "offline") in ("online", "ablation"):
        from insconv.tasks.online import run

        return run(cfg)
    from insconv.tasks.evaluate import evaluate

    return evaluate(cfg)


if __name__ == "__main__":
    main()
