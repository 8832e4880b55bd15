"""torchrl_hrl/transforms/tile_coding.py: CMAC tile coding, as a function and as a TorchRL transform."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_hrl.envs.ship_steering import ShipSteeringEnv
from torchrl_hrl.transforms.tile_coding import TileCoder, TileCoding

LOW, HIGH = [0.0, 0.0, -3.2, -0.3], [150.0, 150.0, 3.2, 0.3]


@given(
    tilings=st.integers(1, 4),
    tiles=st.lists(st.integers(1, 6), min_size=4, max_size=4),
    states=st.lists(st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=4, max_size=4), min_size=1,
                    max_size=16),
)
def test_exactly_one_tile_per_tiling(tilings, tiles, states):
    coder = TileCoder(LOW, HIGH, tiles, num_tilings=tilings)
    index = coder(torch.tensor(states))
    assert index.shape == (len(states), tilings)
    block = index // coder.tiles_per_tiling  # tiling i's tiles live in block i
    assert torch.equal(block, torch.arange(tilings).expand_as(block))
    dense = coder.dense(torch.tensor(states))
    assert torch.equal(dense.sum(-1), torch.full((len(states),), float(tilings)))
    for i in range(tilings):
        block_sum = dense[:, i * coder.tiles_per_tiling:(i + 1) * coder.tiles_per_tiling].sum(-1)
        assert torch.equal(block_sum, torch.ones(len(states)))


@given(x=st.floats(0.0, 10.0), y=st.floats(0.0, 10.0))
def test_nearby_states_share_tiles_far_ones_do_not(x, y):
    coder = TileCoder([0.0, 0.0], [10.0, 10.0], [5, 5], num_tilings=3)
    a = coder(torch.tensor([[x, y]]))
    assert torch.equal(a, coder(torch.tensor([[x, y]])))
    far = coder(torch.tensor([[(x + 5.0) % 10.0, y]]))
    assert not torch.equal(a, far)


def test_offsets_are_equidistant():
    coder = TileCoder([0.0], [9.0], [3], num_tilings=3)  # tile width 3, offsets 0, 1, 2
    idx = coder(torch.tensor([[0.5], [1.5], [2.5], [3.5]])) - coder.base
    assert idx.tolist() == [[0, 0, 0], [0, 0, 1], [0, 1, 1], [1, 1, 1]]  # tiling i switches 1 unit earlier


def test_thesis_tilings_sizes():
    assert TileCoder(LOW, HIGH, [10, 10, 10, 5]).num_features == 5000
    assert TileCoder([0, 0], [1000, 1000], [20, 20]).num_features == 400
    assert TileCoder(LOW, HIGH, [5, 5, 10, 5], num_tilings=3).num_features == 3 * 6 * 6 * 11 * 6


@pytest.mark.parametrize("as_index", [True, False])
def test_transform_specs_and_values(as_index):
    base = ShipSteeringEnv(batch_size=[3], task="gate")
    coder = TileCoder(base.state_low, base.state_high, [10, 10, 10, 5])
    env = TransformedEnv(base, TileCoding(coder, out_key=("tiles", "f"), as_index=as_index))
    check_env_specs(env)
    td = env.rollout(4)
    expected = coder(td["next", "observation"]) if as_index else coder.dense(td["next", "observation"])
    assert torch.equal(td["next", "tiles", "f"], expected)
    reset = env.reset()
    want = coder(reset["observation"]) if as_index else coder.dense(reset["observation"])
    assert torch.equal(reset["tiles", "f"], want)


def test_transform_forward_on_stored_transitions():
    coder = TileCoder([0.0], [1.0], [4])
    t = TileCoding(coder, as_index=True)
    batch = TensorDict(observation=torch.tensor([[0.1], [0.9]]),
                       next=TensorDict(observation=torch.tensor([[0.3], [0.6]]), batch_size=[2]), batch_size=[2])
    out = t(batch)
    assert out["features"].tolist() == [[0], [3]] and out["next", "features"].tolist() == [[1], [2]]


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="same non-zero length"):
        TileCoder([0.0], [1.0, 2.0], [3])
    with pytest.raises(ValueError, match="high must be > low"):
        TileCoder([1.0], [1.0], [3])
    with pytest.raises(ValueError, match="num_tiles"):
        TileCoder([0.0], [1.0], [0])
    with pytest.raises(ValueError, match="num_tilings"):
        TileCoder([0.0], [1.0], [2], num_tilings=0)
    with pytest.raises(TypeError, match="coder"):
        TileCoding("not a coder")
    with pytest.raises(ValueError, match="out_key must differ"):
        TileCoding(TileCoder([0.0], [1.0], [2]), out_key="observation")
    env = ShipSteeringEnv(batch_size=[1])
    with pytest.raises(ValueError, match="expects 2 dims"):
        _ = TransformedEnv(env, TileCoding(TileCoder([0.0, 0.0], [1.0, 1.0], [2, 2]))).observation_spec
