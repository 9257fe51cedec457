"""Train INS-Conv: ``python train.py [hydra overrides]`` (config: conf/train.yaml).

With no arguments it builds the embedded synthetic set if absent and trains the small model on
CPU. Returns the optimised metric to Hydra sweepers (``-m``).
"""

import os
from pathlib import Path

import hydra
from omegaconf import DictConfig

os.environ.setdefault("INSCONV_ROOT", str(Path(__file__).resolve().parent))


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
def main(cfg: DictConfig) -> float:
    from insconv.tasks.train import train

    return train(cfg)


if __name__ == "__main__":
    main()
