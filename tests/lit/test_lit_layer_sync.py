"""SparseBatchNormSync: every SparseBatchNorm of the network points at one process group while
fitting with several processes, and back (the statistics themselves: tests/sparse)."""

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from insconv.lit.layer_sync import SparseBatchNormSync
from insconv.models import InsConvNet
from insconv.sparse import SparseBatchNorm


def _plugin_worker(rank, init, out):
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=2)
    try:
        net = InsConvNet(3, m=4, levels=2, reps=1)
        norms = [m for m in net.modules() if isinstance(m, SparseBatchNorm)]
        SparseBatchNormSync().apply(net)
        applied = all(m.sync_group is not None for m in norms)
        SparseBatchNormSync().revert(net)
        torch.save({"applied": applied, "norms": len(norms), "reverted": all(m.sync_group is None for m in norms)},
                   f"{out}/{rank}.pt")  # fmt: skip
        dist.barrier()  # no process leaves while the other still uses the groups
    finally:
        dist.destroy_process_group()


def test_plugin_points_every_batchnorm_at_a_group_and_back(tmp_path):
    mp.spawn(_plugin_worker, args=(f"file://{tmp_path}/store", str(tmp_path)), nprocs=2, join=True)
    for r in range(2):
        got = torch.load(tmp_path / f"{r}.pt", weights_only=True)
        assert got["norms"] > 0 and got["applied"] and got["reverted"]
    net = SparseBatchNormSync().apply(InsConvNet(3, m=4, levels=2, reps=1))  # one process: nothing to sync
    assert all(m.sync_group is None for m in net.modules() if isinstance(m, SparseBatchNorm))


def _average_worker(rank, init, out):
    from insconv.models import average_running_statistics

    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=2)
    try:
        net = InsConvNet(3, m=4, levels=2, reps=1)
        for i, m in enumerate(m for m in net.modules() if isinstance(m, SparseBatchNorm)):
            m.running_mean.fill_(rank + i)
            m.running_var.fill_(2.0 * rank + 1)
        assert average_running_statistics(net)
        norms = [m for m in net.modules() if isinstance(m, SparseBatchNorm)]
        torch.save({"mean": [m.running_mean.clone() for m in norms], "var": [m.running_var.clone() for m in norms]},
                   f"{out}/{rank}.pt")  # fmt: skip
        dist.barrier()
    finally:
        dist.destroy_process_group()


def test_running_statistics_averaged_over_processes(tmp_path):
    from insconv.models import average_running_statistics

    mp.spawn(_average_worker, args=(f"file://{tmp_path}/store", str(tmp_path)), nprocs=2, join=True)
    got = [torch.load(tmp_path / f"{r}.pt", weights_only=True) for r in range(2)]
    for i, (m0, m1) in enumerate(zip(got[0]["mean"], got[1]["mean"])):
        assert torch.equal(m0, m1) and torch.all(m0 == i + 0.5)
    assert all(torch.all(v == 2.0) for g in got for v in g["var"])
    assert not average_running_statistics(InsConvNet(3, m=4, levels=2, reps=1))  # one process: nothing to do
