"""make_hiro: both levels train with TorchRL losses; bad input fails early."""

from __future__ import annotations

import pytest
import torch
from torchrl.objectives import DDPGLoss

from torchrl_hrl.envs import PointNavEnv
from torchrl_hrl.hiro import make_hiro


def small_agent(**kwargs):
    torch.manual_seed(0)
    args = dict(goal_dims=[0, 1], goal_low=[-5, -5], goal_high=[5, 5], c=5,
                high_keys=("observation", "target"), num_cells=(16, 16), batch_size=16)
    args.update(kwargs)
    return make_hiro(PointNavEnv(batch_size=[4]), **args)


def filled(agent, steps=40):
    agent.env.set_seed(0)
    frames = agent.env.rollout(steps, agent.policy, break_when_any_done=False)
    agent.extend(frames)
    return frames


def grads(params):
    return [p.grad for p in params]


@pytest.mark.parametrize("level", ["low", "high"])
def test_td3_gradients_finite_and_nonzero(level):
    agent = small_agent()
    filled(agent)
    updater = getattr(agent, f"{level}_updater")
    buffer = getattr(agent, f"{level}_buffer")
    out = updater.step(buffer.sample())  # update 0 steps the actor too (policy_delay 2)
    assert set(out.keys()) == {"loss_actor", "loss_qvalue"}
    for name, params in (("actor", updater.actor_params), ("critic", updater.critic_params)):
        gs = grads(params)
        assert all(g is not None for g in gs), f"{level} {name}: parameter without gradient"
        assert all(torch.isfinite(g).all() for g in gs), f"{level} {name}: non-finite gradient"
        assert sum(g.abs().sum() for g in gs) > 0, f"{level} {name}: all-zero gradient"


def test_losses_read_the_hierarchy_keys():
    agent = small_agent()
    assert agent.low_updater.loss.tensor_keys.reward == "intrinsic_reward"
    assert agent.high_updater.loss.tensor_keys.action == "goal"


def test_actor_updates_are_delayed():
    agent = small_agent()
    filled(agent)
    actor = agent.low_actor
    before = [p.detach().clone() for p in actor.parameters()]
    agent.low_updater.step(agent.low_buffer.sample())  # update 0: actor steps
    mid = [p.detach().clone() for p in actor.parameters()]
    agent.low_updater.step(agent.low_buffer.sample())  # update 1: critic only
    after = [p.detach().clone() for p in actor.parameters()]
    assert any(not torch.equal(a, b) for a, b in zip(before, mid, strict=False))
    assert all(torch.equal(a, b) for a, b in zip(mid, after, strict=False))


def test_segments_reach_the_high_buffer_and_get_corrected():
    agent = small_agent()
    filled(agent, steps=40)  # 4 envs x 40 steps, c = 5 -> 32 complete segments
    assert len(agent.high_buffer) == 32
    batch = agent.high_buffer.sample()
    assert ("correction", "index") in batch.keys(True)
    assert batch["goal"].shape == (16, 2)
    assert (batch["goal"].abs() <= 5).all()


def test_update_returns_both_levels_metrics():
    agent = small_agent()
    filled(agent)
    metrics = agent.update(low_updates=3, high_updates=2)
    for k in ("train/low_loss_qvalue", "train/low_loss_actor", "train/high_loss_qvalue",
              "train/high_relabel_fraction"):
        assert k in metrics and torch.isfinite(torch.tensor(metrics[k]))


def test_accepts_another_torchrl_loss():
    agent = small_agent(low_loss=lambda a, q, spec: DDPGLoss(a, q),
                        high_loss=lambda a, q, spec: DDPGLoss(a, q))
    filled(agent)
    metrics = agent.update(low_updates=2, high_updates=2)
    assert "train/low_loss_value" in metrics and "train/high_loss_value" in metrics


def test_without_correction_goals_are_kept():
    agent = small_agent(correction=False)
    filled(agent)
    batch = agent.high_buffer.sample()
    assert ("correction", "index") not in batch.keys(True)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(c=0), "c must be a positive int"),
        (dict(goal_dims=[0, 2]), "goal_dims"),
        (dict(goal_low=[-5], goal_high=[5]), "goal_low and goal_high"),
        (dict(goal_low=[5, 5], goal_high=[-5, -5]), "goal_low must be < goal_high"),
        (dict(high_keys=("observation", "nope")), "high_keys"),
        (dict(low_observation_dims=[7]), "low_observation_dims"),
    ],
)
def test_bad_input_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        small_agent(**kwargs)


def test_state_dict_round_trip():
    agent = small_agent()
    filled(agent)
    agent.update(low_updates=2, high_updates=2)
    other = small_agent()
    other.load_state_dict(agent.state_dict())
    for a, b in zip(agent.low_actor.parameters(), other.low_actor.parameters(), strict=False):
        assert torch.equal(a, b)
    assert len(other.low_buffer) == len(agent.low_buffer)
    assert other.low_updater.num_updates == agent.low_updater.num_updates
