"""SparseBatchNorm synchronised over two gloo processes = one BatchNorm over their rows joined."""

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from insconv.sparse import SparseBatchNorm, SparseTensor

C = 5
SIZES = {"unequal": (37, 12), "one empty": (29, 0)}


def _data(sizes, seed=3):
    g = torch.Generator().manual_seed(seed)
    n = sum(sizes)
    x = torch.randn(n, C, dtype=torch.float64, generator=g) * 3 + 1.5
    w = torch.randn(n, C, dtype=torch.float64, generator=g)  # the loss's weights per output
    return x, w


def _bn(momentum):
    bn = SparseBatchNorm(C, momentum=momentum).double()
    with torch.no_grad():
        bn.weight.copy_(torch.linspace(0.5, 1.5, C))
        bn.bias.copy_(torch.linspace(-1, 1, C))
    return bn


def _coords(n):
    return torch.stack([torch.zeros(n, dtype=torch.int32), torch.arange(n, dtype=torch.int32),
                        torch.zeros(n, dtype=torch.int32), torch.zeros(n, dtype=torch.int32)], 1)  # fmt: skip


def _worker(rank, init, sizes, momentum, out):
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=2)
    try:
        x, w = _data(sizes)
        lo = sum(sizes[:rank])
        xr = x[lo : lo + sizes[rank]].clone().requires_grad_(True)
        bn = _bn(momentum)
        bn.sync_group = dist.new_group()
        for _ in range(2):  # two steps: the running statistics advance twice
            y = bn(SparseTensor(_coords(sizes[rank]), xr)).feats
        (y * w[lo : lo + sizes[rank]]).sum().backward()
        grads = torch.cat([bn.weight.grad, bn.bias.grad])
        dist.all_reduce(grads)  # what DDP sums (and averages) over the processes
        torch.save({"y": y.detach(), "dx": xr.grad, "dparams": grads, "mean": bn.running_mean,
                    "var": bn.running_var, "tracked": bn.num_batches_tracked}, f"{out}/{rank}.pt")  # fmt: skip
        dist.barrier()  # no process leaves while the other still uses the groups
    finally:
        dist.destroy_process_group()


@pytest.mark.parametrize("momentum", [0.1, None])
@pytest.mark.parametrize("case", sorted(SIZES))
def test_synced_batchnorm_equals_one_batchnorm_over_both_processes(tmp_path, case, momentum):
    sizes = SIZES[case]
    mp.spawn(_worker, args=(f"file://{tmp_path}/store", sizes, momentum, str(tmp_path)), nprocs=2, join=True)
    x, w = _data(sizes)
    x.requires_grad_(True)
    ref = _bn(momentum)
    for _ in range(2):
        y = ref(SparseTensor(_coords(x.shape[0]), x)).feats
    (y * w).sum().backward()
    got = [torch.load(tmp_path / f"{r}.pt", weights_only=True) for r in range(2)]
    tol = {"atol": 1e-12, "rtol": 1e-12}
    torch.testing.assert_close(torch.cat([g["y"] for g in got]), y.detach(), **tol)
    torch.testing.assert_close(torch.cat([g["dx"] for g in got]), x.grad, **tol)
    for g in got:
        torch.testing.assert_close(g["dparams"], torch.cat([ref.weight.grad, ref.bias.grad]), **tol)
        torch.testing.assert_close(g["mean"], ref.running_mean, **tol)
        torch.testing.assert_close(g["var"], ref.running_var, **tol)
        assert int(g["tracked"]) == int(ref.num_batches_tracked) == 2


def test_sync_group_is_not_state():
    bn = SparseBatchNorm(C)
    bn.sync_group = object()
    assert set(bn.state_dict()) == {"weight", "bias", "running_mean", "running_var", "num_batches_tracked"}
    bn.eval()  # evaluation uses the running statistics, no process group
    x = torch.randn(4, C)
    torch.testing.assert_close(bn(SparseTensor(_coords(4), x)).feats, torch.nn.functional.batch_norm(
        x, bn.running_mean, bn.running_var, bn.weight, bn.bias, training=False))  # fmt: skip

