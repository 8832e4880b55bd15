"""torchrl_hrl.attribution: integrated gradients against captum, completeness, path IG,
TensorDict inputs, one batched pass, bad input."""

from __future__ import annotations

import pytest
import torch
from captum.attr import IntegratedGradients
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_hrl.attribution import (
    METHODS,
    integrated_gradients,
    path_integrated_gradients,
    quadrature,
)


def mlp(n_in: int, n_out: int = 1, hidden: int = 16, seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(n_in, hidden), nn.Tanh(), nn.Linear(hidden, hidden),
                         nn.Softplus(), nn.Linear(hidden, n_out)).double()


class Counting(nn.Module):
    """Counts forward calls of the wrapped module (the one-batched-pass claim)."""

    def __init__(self, module):
        super().__init__()
        self.module, self.calls = module, 0

    def forward(self, x):
        self.calls += 1
        return self.module(x)


@pytest.mark.parametrize("method", METHODS)
def test_matches_captum_on_random_mlps(method):
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(7, 5, generator=gen, dtype=torch.float64)
    b = torch.randn(7, 5, generator=gen, dtype=torch.float64)
    net = mlp(5, 3)
    n = 20
    ours = integrated_gradients(net, x, b, n_steps=n, method=method, target=2)
    theirs = IntegratedGradients(net).attribute(x, b, target=2, n_steps=n, method=method)
    if method == "riemann_trapezoid":
        # captum's trapezoid weights are 1/n (halved at the ends), summing to (n - 1) / n; ours
        # are 1/(n - 1) (halved), summing to 1, at the same points: the ratio is exact.
        theirs = theirs * n / (n - 1)
    torch.testing.assert_close(ours.attributions, theirs, atol=1e-5, rtol=0)


def test_per_row_targets_match_captum():
    x = torch.randn(6, 4, dtype=torch.float64)
    net = mlp(4, 3, seed=2)
    target = torch.tensor([0, 1, 2, 2, 1, 0])
    ours = integrated_gradients(net, x, n_steps=16, target=target)
    theirs = IntegratedGradients(net).attribute(x, target=target, n_steps=16)
    torch.testing.assert_close(ours.attributions, theirs, atol=1e-5, rtol=0)


@settings(max_examples=25, deadline=None)
@given(rows=st.integers(1, 6), width=st.integers(1, 9), hidden=st.integers(2, 24),
       seed=st.integers(0, 10_000))
def test_completeness_at_64_gauss_legendre_steps(rows, width, hidden, seed):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(rows, width, generator=gen, dtype=torch.float64)
    b = torch.randn(rows, width, generator=gen, dtype=torch.float64)
    net = mlp(width, hidden=hidden, seed=seed)
    out = integrated_gradients(net, x, b, n_steps=64)
    diff = (net(x) - net(b)).squeeze(-1)
    torch.testing.assert_close(out.output - out.baseline_output, diff)
    assert (out.delta.abs() <= 1e-4 * diff.abs() + 1e-12).all(), (out.delta, diff)
    torch.testing.assert_close(out.attributions.sum(-1) + out.delta, diff)


def test_quadrature_rules_integrate_what_they_should():
    for method in METHODS:
        a, w = quadrature(method, 10)
        assert a.shape == w.shape == (10,) and ((0 <= a) & (a <= 1)).all()
        assert abs(float(w.sum()) - 1.0) < 1e-12, method  # constants integrate exactly
    a, w = quadrature("gausslegendre", 5)
    assert abs(float((w * a**9).sum()) - 0.1) < 1e-12  # degree 2n - 1
    a, w = quadrature("riemann_middle", 4)
    assert a.tolist() == [0.125, 0.375, 0.625, 0.875]


def test_one_batched_forward_and_backward_or_chunks():
    net = Counting(mlp(3, seed=3))
    x = torch.randn(10, 3, dtype=torch.float64)
    whole = integrated_gradients(net, x, n_steps=32)
    assert net.calls == 2  # F(x) and F(b) in one pass, all 32 * 10 path rows in one more
    net.calls = 0
    chunked = integrated_gradients(net, x, n_steps=32, max_rows_per_chunk=100)
    assert net.calls == 1 + 4  # 20 end rows in one chunk, 320 path rows in chunks of 100
    torch.testing.assert_close(chunked.attributions, whole.attributions)
    torch.testing.assert_close(chunked.delta, whole.delta)


def test_path_ig_over_a_100_point_trajectory_sums_to_the_change():
    net = mlp(4, seed=4)
    gen = torch.Generator().manual_seed(5)
    steps = 0.3 * torch.randn(100, 3, 4, generator=gen, dtype=torch.float64)
    path = steps.cumsum(0)  # a random walk: 100 points, 3 rows
    out = path_integrated_gradients(lambda z: net(z), path, steps_per_segment=8,
                                    groups={"first": [0, 1], "rest": slice(2, 4)})
    change = (net(path[-1]) - net(path[0])).squeeze(-1)
    assert out.per_point.shape == (99, 3) and out.segments.shape == (99, 3, 4)
    assert ((out.per_point.sum(0) - change).abs() <= 1e-4 * change.abs()).all()
    torch.testing.assert_close(out.start_output, net(path[0]).squeeze(-1))
    torch.testing.assert_close(out.end_output, net(path[-1]).squeeze(-1))
    torch.testing.assert_close(out.per_group["first"] + out.per_group["rest"], out.per_point)
    torch.testing.assert_close(out.total, out.segments.sum(0))
    # each segment is the plain IG of the move from point i to point i + 1
    seg = integrated_gradients(net, path[42], path[41], n_steps=8)
    torch.testing.assert_close(out.segments[41], seg.attributions)


def test_tensordict_inputs_with_nested_and_group_keys():
    """A TensorDictModule over a root entry and a group's per-agent entry: the attributions have
    the inputs' structure and equal IG of the same network on the concatenated tensor."""
    net = mlp(2 + 3 * 2, seed=6)

    def value(obs, agent_obs):
        return net(torch.cat([obs, agent_obs.flatten(-2)], -1))

    module = TensorDictModule(value, in_keys=["obs", ("agents", "obs")], out_keys=["value"])
    gen = torch.Generator().manual_seed(7)
    td = TensorDict(obs=torch.randn(5, 2, generator=gen, dtype=torch.float64),
                    agents=TensorDict(obs=torch.randn(5, 3, 2, generator=gen, dtype=torch.float64),
                                      batch_size=[5, 3]),
                    step=torch.arange(5), batch_size=[5])
    base = td.select("obs", ("agents", "obs")).apply(lambda t: torch.full_like(t, 0.5))
    out = integrated_gradients(module, td, base, n_steps=24)
    assert set(out.attributions.keys(True, True)) == {"obs", ("agents", "obs")}
    assert out.attributions["agents"].batch_size == (5, 3)
    flat = torch.cat([td["obs"], td["agents", "obs"].flatten(-2)], -1)
    ref = integrated_gradients(net, flat, torch.full_like(flat, 0.5), n_steps=24)
    got = torch.cat([out.attributions["obs"], out.attributions["agents", "obs"].flatten(-2)], -1)
    torch.testing.assert_close(got, ref.attributions)
    torch.testing.assert_close(out.delta, ref.delta)
    assert "value" not in td.keys() and td["step"].tolist() == list(range(5))  # input untouched

    end = td.select("obs", ("agents", "obs"))
    path = torch.stack([end * s for s in (0.0, 0.5, 1.0)])
    pig = path_integrated_gradients(module, path, steps_per_segment=16,
                                    groups={"team": [("agents", "obs")]})
    assert set(pig.per_group) == {"team"} and pig.per_group["team"].shape == (2, 5)
    change = (value(td["obs"], td["agents", "obs"]) - value(0 * td["obs"], 0 * td["agents", "obs"]))
    torch.testing.assert_close(pig.per_point.sum(0), change.squeeze(-1), atol=1e-6, rtol=1e-4)


def test_bad_input_is_refused_with_the_argument_named():
    net = mlp(3)
    x = torch.randn(4, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"baseline has shape \(4, 2\)"):
        integrated_gradients(net, x, torch.zeros(4, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="pass target="):
        integrated_gradients(mlp(3, 2), x)
    with pytest.raises(ValueError, match="method must be one of"):
        integrated_gradients(net, x, method="simpson")
    with pytest.raises(ValueError, match="n_steps must be >= 2"):
        integrated_gradients(net, x, n_steps=1, method="riemann_left")
    with pytest.raises(ValueError, match="one output per row"):
        integrated_gradients(lambda z: net(z).sum(), x)
    td = TensorDict(obs=x, act=x.clone(), batch_size=[4])
    module = TensorDictModule(lambda o, a: net(o + a), in_keys=["obs", "act"], out_keys=["v"])
    with pytest.raises(ValueError, match=r"baseline lacks the input entries \['act'\]"):
        integrated_gradients(module, td, TensorDict(obs=x, batch_size=[4]))
    with pytest.raises(ValueError, match=r"baseline\['obs'\] has shape"):
        integrated_gradients(module, td, TensorDict(obs=x[:, :2], act=x, batch_size=[4]))
    with pytest.raises(ValueError, match="output_key='w'"):
        integrated_gradients(module, td, output_key="w")
    with pytest.raises(ValueError, match="path needs at least 2 points"):
        path_integrated_gradients(net, x[None])
    with pytest.raises(ValueError, match=r"groups\['g'\]"):
        path_integrated_gradients(net, torch.stack([x, x]), groups={"g": [5]})
    assert set(td.keys()) == {"obs", "act"}  # nothing written on error


def test_a_baseline_row_is_shared_and_float32_works():
    net = mlp(3).float()
    x = torch.randn(4, 3)
    one = integrated_gradients(net, x, torch.ones(3), n_steps=64)
    full = integrated_gradients(net, x, torch.ones(4, 3), n_steps=64)
    torch.testing.assert_close(one.attributions, full.attributions)
    assert one.attributions.dtype == torch.float32
    assert (one.delta.abs() < 1e-4).all()
