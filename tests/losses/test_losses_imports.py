import subprocess
import sys


def test_losses_and_metrics_import_neither_hydra_nor_lightning():
    code = (
        "import sys, insconv.losses, insconv.metrics.semantic, insconv.metrics.instance_ap, "
        "insconv.metrics.approx_error\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in "
        "('lightning', 'pytorch_lightning', 'hydra', 'omegaconf')]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
