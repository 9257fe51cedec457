"""Each INS layer in exact mode equals its full counterpart over random growth sequences;
the ins / ins_np rules match a brute-force evaluation of Eq. 5-7."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from incremental.inckit import GraphRunner, align, randomise_bn, scene_sequence
from torch import nn

from insconv.incremental import layers as inc_layers
from insconv.incremental.layers import (
    IncAdd,
    IncBatchNorm,
    IncConcat,
    IncDownConv,
    IncLinear,
    IncPointwise,
    IncSubMConv,
    IncUpConv,
    activation_fn,
)
from insconv.incremental.neighbour import NeighbourWeights
from insconv.sparse import (
    SparseBatchNorm,
    SparseDownConv3d,
    SparseLeakyReLU,
    SparseLinear,
    SparseReLU,
    SparseTensor,
    SparseUpConv3d,
    SubMConv3d,
    kernel_offsets,
)

DT = torch.float64
TOL = 1e-10


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _ssc(cin=3, cout=4, k=3, dil=1, bias=False, seed=0):
    torch.manual_seed(seed)
    m = SubMConv3d(cin, cout, k, dil, bias=bias).to(DT)
    if bias:
        m.bias.data.normal_()
    return m


def _check_sequence(runner: GraphRunner, full_fn, seq, level: int = 0) -> int:
    """Step ``runner`` through ``seq`` (exact mode) and compare its output with ``full_fn``
    (SparseTensor of the current scene -> SparseTensor) after every step; returns steps."""
    for fr in seq.frames:
        runner.step(fr.coords, fr.feats)
        coords, feats = runner.scene()
        with torch.no_grad():
            ref = full_fn(SparseTensor(coords.clone(), feats.clone()))
        got = runner.value()
        want = align(ref.coords, ref.feats, runner.coords(level))
        assert got.shape == want.shape
        assert (got - want).abs().max().item() < TOL
    return len(seq.frames)


def _ssc_graph(module, then=None, after=None):
    """input -> SSC ``module`` [-> ``then(conv)`` [-> SSC ``after``]]: the last op is the output,
    so a middle layer is checked both as a stored/view value and through its residuals."""

    def build(inp):
        conv = IncSubMConv(module, inp, "conv")
        ops = [conv]
        if then is not None:
            ops.append(then(conv))
        if after is not None:
            ops.append(IncSubMConv(after, ops[-1], "after"))

        def fwd(ctx, x):
            for op in ops:
                x = op(ctx, x)
            return x

        return ops[-1], fwd, ops

    return build


@pytest.mark.parametrize("k,dil,bias", [(3, 1, False), (3, 1, True), (3, 2, False), (5, 1, False)])
def test_ssc_exact_equals_full(k, dil, bias):
    mod = _ssc(k=k, dil=dil, bias=bias)
    seq = scene_sequence(frames=8, seed=1)
    n = _check_sequence(GraphRunner(1, 3, _ssc_graph(mod)), lambda x: mod(x), seq)
    assert n == 8


def test_batchnorm_exact_equals_full():
    conv, after = _ssc(), _ssc(cin=4, cout=2, seed=1)
    bn = randomise_bn(SparseBatchNorm(4), 3).to(DT).eval()
    seq = scene_sequence(frames=8, seed=2)
    _check_sequence(GraphRunner(1, 3, _ssc_graph(conv, lambda c: IncBatchNorm(bn, c, "bn"))),
                    lambda x: bn(conv(x)), seq)
    _check_sequence(GraphRunner(1, 3, _ssc_graph(conv, lambda c: IncBatchNorm(bn, c, "bn"), after)),
                    lambda x: after(bn(conv(x))), seq)


@pytest.mark.parametrize("act", [SparseReLU(), SparseLeakyReLU(0.1), nn.Tanh(), nn.GELU(), nn.Sigmoid(), nn.Softplus()])
def test_nonlinearity_exact_equals_full(act):
    conv, after = _ssc(), _ssc(cin=4, cout=2, seed=1)
    fn = activation_fn(act)
    seq = scene_sequence(frames=8, seed=3)

    def full(x):
        y = conv(x)
        return y.replace(fn(y.feats))

    _check_sequence(GraphRunner(1, 3, _ssc_graph(conv, lambda c: IncPointwise(act, c, "act"))), full, seq)
    _check_sequence(GraphRunner(1, 3, _ssc_graph(conv, lambda c: IncPointwise(act, c, "act"), after)),
                    lambda x: after(full(x)), seq)


def test_chained_nonlinearities_exact_equal_full():
    """Two activations with g(0) != 0 in a row: the first one's previous value on new rows
    must read as 0 (an inactive site), not g(0)."""
    conv, after = _ssc(), _ssc(cin=4, cout=2, seed=1)
    sig, soft = nn.Sigmoid(), nn.Softplus()
    seq = scene_sequence(frames=8, seed=12)

    def build(inp):
        c = IncSubMConv(conv, inp, "conv")
        a = IncPointwise(sig, c, "sig")
        b = IncPointwise(soft, a, "soft")
        o = IncSubMConv(after, b, "after")
        ops = [c, a, b, o]

        def fwd(ctx, x):
            for op in ops:
                x = op(ctx, x)
            return x

        return o, fwd, ops

    def full(x):
        y = conv(x)
        return after(y.replace(F.softplus(torch.sigmoid(y.feats))))

    _check_sequence(GraphRunner(1, 3, build), full, seq)


def test_activation_without_ins_counterpart_raises():
    with pytest.raises(ValueError, match="no INS counterpart"):
        activation_fn(nn.Linear(2, 2))


@pytest.mark.parametrize("bias", [False, True])
def test_linear_1x1_and_heads_exact_equals_full(bias):
    conv, after = _ssc(), _ssc(cin=5, cout=2, seed=1)
    torch.manual_seed(4)
    lin = SparseLinear(4, 5, bias=bias).to(DT)
    if bias:
        lin.linear.bias.data.normal_()
    seq = scene_sequence(frames=8, seed=4)
    _check_sequence(GraphRunner(1, 3, _ssc_graph(conv, lambda c: IncLinear(lin.linear, c, "lin"))),
                    lambda x: lin(conv(x)), seq)
    _check_sequence(GraphRunner(1, 3, _ssc_graph(conv, lambda c: IncLinear(lin.linear, c, "lin"), after)),
                    lambda x: after(lin(conv(x))), seq)


def test_add_and_concat_exact_equal_full():
    """Residual add and concat of the input with an SSC of it (different residual sets in
    exact mode, so the union path is exercised)."""
    mod = _ssc(cin=3, cout=3, seed=5)
    seq = scene_sequence(frames=8, seed=5)

    def build_add(inp):
        conv = IncSubMConv(mod, inp, "conv")
        add = IncAdd(inp, conv, "add")
        return add, lambda ctx, x: add(ctx, x, conv(ctx, x)), [conv, add]

    def build_cat(inp):
        conv = IncSubMConv(mod, inp, "conv")
        cat = IncConcat((inp, conv), "cat")
        return cat, lambda ctx, x: cat(ctx, x, conv(ctx, x)), [conv, cat]

    _check_sequence(GraphRunner(1, 3, build_add), lambda x: x.replace(x.feats + mod(x).feats), seq)
    _check_sequence(GraphRunner(1, 3, build_cat), lambda x: x.replace(torch.cat([x.feats, mod(x).feats], 1)), seq)


@pytest.mark.parametrize("bias", [False, True])
def test_down_conv_exact_equals_full(bias):
    torch.manual_seed(6)
    down = SparseDownConv3d(3, 4, bias=bias).to(DT)
    if bias:
        down.bias.data.normal_()
    seq = scene_sequence(frames=8, seed=6)

    def build(inp):
        d = IncDownConv(down, inp, "down")
        return d, lambda ctx, x: d(ctx, x), [d]

    _check_sequence(GraphRunner(2, 3, build), lambda x: down(x), seq, level=1)


@pytest.mark.parametrize("bias", [False, True])
def test_up_conv_exact_equals_full(bias):
    """input -> SSC -> stride-2 down -> ReLU -> transposed up onto the SSC's sites."""
    conv = _ssc(seed=7)
    torch.manual_seed(7)
    down = SparseDownConv3d(4, 5).to(DT)
    up = SparseUpConv3d(5, 4, bias=bias).to(DT)
    if bias:
        up.bias.data.normal_()
    seq = scene_sequence(frames=8, seed=7)

    def build(inp):
        c = IncSubMConv(conv, inp, "conv")
        d = IncDownConv(down, c, "down")
        r = IncPointwise(SparseReLU(), d, "relu")
        u = IncUpConv(up, r, "up")

        def fwd(ctx, x):
            h = c(ctx, x)
            dm = d(ctx, h)
            return u(ctx, r(ctx, dm), skip_rows=h.rows, down_rows=dm.rows)

        return u, fwd, [c, d, r, u]

    def full(x):
        h = conv(x)
        coarse = down(h)
        return up(coarse.replace(F.relu(coarse.feats)), h)

    _check_sequence(GraphRunner(2, 3, build), full, seq)


# -- ins / ins_np rules --------------------------------------------------------------------------
def _dense_lookup(coords):
    return {tuple(c.tolist()): i for i, c in enumerate(coords)}


def test_ssc_ins_rule_matches_eq5():
    """ins: old rows of B get sum_i W_i dx_{u+i} over neighbours in B, new rows the full value
    over all current neighbours, rows outside B keep their value (no dilation)."""
    mod = _ssc(k=3, seed=8)
    seq = scene_sequence(frames=3, seed=8)
    runner = GraphRunner(1, 3, _ssc_graph(mod), mode="ins")
    runner.step(seq.frames[0].coords, seq.frames[0].feats)
    x_prev = runner.scene()[1].clone()
    y_prev = runner.value().clone()
    n_prev = x_prev.shape[0]
    fr = seq.frames[1]
    msg = runner.step(fr.coords, fr.feats)
    coords, x_now = runner.scene()
    y_now = runner.value()
    index = _dense_lookup(coords)
    b = set(msg.rows.tolist())
    assert b == set(index[tuple(c.tolist())] for c in fr.coords)  # no dilation
    offs = kernel_offsets(3).tolist()
    w = mod.weight.detach()
    for u in range(coords.shape[0]):
        if u not in b:
            if u < n_prev:
                assert torch.allclose(y_now[u], y_prev[u], atol=TOL)
            continue
        acc = torch.zeros(4, dtype=DT)
        for k, o in enumerate(offs):
            q = (int(coords[u, 0]), *(int(coords[u, j + 1]) + o[j] for j in range(3)))
            v = index.get(q)
            if v is None:
                continue
            if u >= n_prev:  # new row: full value over current neighbours
                acc += x_now[v] @ w[k]
            elif v in b:  # old row: residuals of neighbours in B only
                dx = x_now[v] - (x_prev[v] if v < n_prev else 0)
                acc += dx @ w[k]
        want = acc if u >= n_prev else y_prev[u] + acc
        assert torch.allclose(y_now[u], want, atol=TOL)


def test_ssc_ins_np_rule_matches_eq6_eq7():
    mod = _ssc(k=3, seed=9)
    g = torch.Generator().manual_seed(9)
    npw = NeighbourWeights(torch.randn(3, generator=g, dtype=DT), torch.tensor(0.3, dtype=DT),
                           torch.tensor(0.7, dtype=DT))
    seq = scene_sequence(frames=3, seed=9, change_frac=0.3)

    def build(inp):
        conv = IncSubMConv(mod, inp, "conv")
        conv.neighbour = npw
        return conv, lambda ctx, x: conv(ctx, x), [conv]

    runner = GraphRunner(1, 3, build, mode="ins_np")
    runner.step(seq.frames[0].coords, seq.frames[0].feats)
    x_prev = runner.scene()[1].clone()
    y_prev = runner.value().clone()
    n_prev = x_prev.shape[0]
    fr = seq.frames[1]
    msg = runner.step(fr.coords, fr.feats)
    coords, x_now = runner.scene()
    y_now = runner.value()
    index = _dense_lookup(coords)
    b = set(msg.rows.tolist())
    offs = kernel_offsets(3).tolist()
    w = mod.weight.detach()

    def nbrs(u):
        out = []
        for k, o in enumerate(offs):
            v = index.get((int(coords[u, 0]), *(int(coords[u, j + 1]) + o[j] for j in range(3))))
            if v is not None:
                out.append((k, v))
        return out

    def xp(v):
        return x_prev[v] if v < n_prev else torch.zeros(3, dtype=DT)

    def dx(v):
        return x_now[v] - xp(v)

    def estimate(m):  # Eq. 6-7 (with the gain)
        ns = [v for _, v in nbrs(m) if v in b]
        s = torch.stack([(xp(m) - xp(v)) @ npw.weight + npw.bias for v in ns])
        a = torch.softmax(s, 0)
        return npw.gamma * sum(a[i] * dx(v) for i, v in enumerate(ns))

    checked_shell = 0
    for u in sorted(b):
        acc = torch.zeros(4, dtype=DT)
        for k, v in nbrs(u):
            d = dx(v) if v in b else estimate(v)
            checked_shell += v not in b
            acc += ((xp(v) + d) if u >= n_prev else d) @ w[k]
        want = acc if u >= n_prev else y_prev[u] + acc
        assert torch.allclose(y_now[u], want, atol=1e-9)
    assert checked_shell > 0


@pytest.mark.parametrize("rule", ["restrict", "siblings"])
def test_up_conv_sibling_rule(rule):
    """restrict: the transposed conv updates exactly the level's residual set; siblings: all
    children of its parents (one level, never compounding)."""
    torch.manual_seed(10)
    down, up = SparseDownConv3d(3, 4).to(DT), SparseUpConv3d(4, 3).to(DT)
    seq = scene_sequence(frames=3, seed=10)

    def build(inp):
        d = IncDownConv(down, inp, "down")
        u = IncUpConv(up, d, "up")

        def fwd(ctx, x):
            dm = d(ctx, x)
            return u(ctx, dm, skip_rows=x.rows, down_rows=dm.rows)

        return u, fwd, [d, u]

    runner = GraphRunner(2, 3, build, mode="ins", up_rule=rule)
    runner.step(seq.frames[0].coords, seq.frames[0].feats)
    fr = seq.frames[1]
    msg = runner.step(fr.coords, fr.feats)
    b = runner.pyr.levels[0].sites.lookup(fr.coords)
    parents = torch.unique(runner.pyr.parents(0, b)[0])
    if rule == "restrict":
        assert torch.equal(msg.rows, torch.sort(b).values)
    else:
        assert torch.equal(msg.rows, runner.pyr.children(1, parents))
        assert msg.rows.numel() > b.numel()


def test_union_rows_keeps_one_shared_row_set_and_spreads_the_rest():
    a = inc_layers.Msg(0, torch.tensor([2, 5, 9]), torch.ones(3, 2))
    empty = inc_layers.Msg(0, a.rows[:0], torch.zeros(0, 2))
    rows, pos = inc_layers.union_rows((a, empty))
    assert rows is a.rows and pos[0] is None  # geometry memoised on a.rows stays valid
    assert torch.equal(inc_layers.spread(empty.delta, pos[1], 3), torch.zeros(3, 2))
    same = inc_layers.Msg(0, a.rows.clone(), torch.full((3, 2), 2.0))
    rows, pos = inc_layers.union_rows((empty, a, same))
    assert rows is a.rows and pos[1:] == [None, None]
    b = inc_layers.Msg(0, torch.tensor([1, 5]), torch.full((2, 2), 3.0))
    s = inc_layers.add_msgs(a, b)
    assert torch.equal(s.rows, torch.tensor([1, 2, 5, 9]))
    assert torch.equal(s.delta[:, 0], torch.tensor([3.0, 1.0, 4.0, 1.0]))
