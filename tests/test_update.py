"""The update operator: DPVO's parameter names, outputs on random input, neighbours and aggregation."""
import torch

from dinovo_slam.frontend.update import GradientClip, SoftAgg, UpdateOperator, track_neighbours

# DPVO's `update.*` state-dict keys (dpvo/net.py `Update`, dpvo/blocks.py), without `update.` and `lmbda`
DPVO_UPDATE_KEYS = sorted(
    [f"{m}.{i}.{p}" for m in ("c1", "c2") for i in (0, 2) for p in ("weight", "bias")]
    + [f"norm.{p}" for p in ("weight", "bias")]
    + [f"{a}.{f}.{p}" for a in ("agg_kk", "agg_ij") for f in ("f", "g", "h") for p in ("weight", "bias")]
    + [f"gru.{i}.{p}" for i in (0, 2) for p in ("weight", "bias")]
    + [f"gru.{i}.{b}.{p}" for i in (1, 3) for b in ("gate.0", "res.0", "res.2") for p in ("weight", "bias")]
    + [f"corr.{i}.{p}" for i in (0, 2, 3, 5) for p in ("weight", "bias")]
    + [f"{h}.1.{p}" for h in ("d", "w") for p in ("weight", "bias")]
)


def random_graph(E=60, patches=12, frames=6, seed=0):
    """E distinct (patch, target) edges; patch k is hosted by frame k % frames."""
    g = torch.Generator().manual_seed(seed)
    pairs = torch.randperm(patches * frames, generator=g)[:E]
    kk, jj = pairs // frames, pairs % frames
    return kk % frames, jj, kk, g


def test_parameter_names_and_shapes_mirror_dpvo():
    op = UpdateOperator(384, 3)
    sd = op.state_dict()
    assert sorted(sd) == DPVO_UPDATE_KEYS
    assert sd["corr.0.weight"].shape == (384, 882)
    assert sd["d.1.weight"].shape == (2, 384) and sd["w.1.weight"].shape == (2, 384)
    assert sd["agg_kk.g.weight"].shape == (384, 384)


def test_outputs_finite_and_weights_in_unit_interval():
    torch.manual_seed(0)
    op = UpdateOperator(64, 3)
    ii, jj, kk, g = random_graph()
    E = kk.numel()
    net, delta, weight = op(torch.zeros(E, 64), torch.randn(E, 64, generator=g),
                            5 * torch.randn(E, 882, generator=g), ii, jj, kk)
    assert net.shape == (E, 64) and delta.shape == (E, 2) and weight.shape == (E, 2)
    assert torch.isfinite(net).all() and torch.isfinite(delta).all()
    assert ((weight > 0) & (weight < 1)).all()


def test_edges_are_independent_of_their_order():
    """Permuting the edges permutes the outputs: neighbours and groups come from ids, not positions."""
    torch.manual_seed(1)
    op = UpdateOperator(32, 3).double()
    ii, jj, kk, g = random_graph(E=40, seed=3)
    E = kk.numel()
    net0, inp, corr = (torch.randn(E, n, generator=g, dtype=torch.float64) for n in (32, 32, 882))
    out = op(net0, inp, corr, ii, jj, kk)
    p = torch.randperm(E, generator=g)
    outp = op(net0[p], inp[p], corr[p], ii[p], jj[p], kk[p])
    for a, b in zip(out, outp):
        torch.testing.assert_close(a[p], b)


def test_track_neighbours_are_the_adjacent_targets_of_the_same_patch():
    kk = torch.tensor([0, 0, 0, 1, 1, 2])
    jj = torch.tensor([5, 2, 3, 4, 1, 7])
    ix, jx = track_neighbours(kk, jj)
    # patch 0: targets 2 (edge 1) -> 3 (edge 2) -> 5 (edge 0); patch 1: 1 (edge 4) -> 4 (edge 3)
    assert ix.tolist() == [2, -1, 1, 4, -1, -1]
    assert jx.tolist() == [-1, 2, 0, -1, 3, -1]


def test_soft_aggregation_of_identical_rows_is_per_group():
    torch.manual_seed(2)
    agg = SoftAgg(8).double()
    x = torch.randn(3, 8, dtype=torch.float64)
    rows = x[torch.tensor([0, 0, 1, 2, 2, 2])]
    key = torch.tensor([7, 7, 3, 9, 9, 9])
    out = agg(rows, key)
    # a group of identical rows averages to that row: h(f(x)); groups do not mix
    torch.testing.assert_close(out, agg.h(agg.f(rows)))


def test_gradient_clip_bounds_the_gradient():
    x = torch.zeros(3, requires_grad=True)
    (GradientClip()(x) * torch.tensor([5.0, -5.0, 0.001])).sum().backward()
    torch.testing.assert_close(x.grad, torch.tensor([0.01, -0.01, 0.001]))
