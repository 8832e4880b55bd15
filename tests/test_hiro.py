"""make_hiro: both levels train with TorchRL losses; bad input fails early."""

from __future__ import annotations

import dataclasses
import pickle

import pytest
import torch
from torchrl.objectives import DDPGLoss

from torchrl_hrl.envs import PointNavEnv
from torchrl_hrl.hiro import HIRO, GoalSpace, TD3Settings, make_hiro


def small_agent(num_envs=4, goal=None, td3=None, **kwargs):
    torch.manual_seed(0)
    base = PointNavEnv(batch_size=[num_envs])
    args = dict(c=5, high_keys=("observation", "target"))
    args.update(kwargs)
    agent = make_hiro(base.full_observation_spec, base.full_action_spec,
                      goal or GoalSpace(dims=[0, 1], low=[-5, -5], high=[5, 5]),
                      td3=td3 or TD3Settings(num_cells=(16, 16), batch_size=16), **args)
    return agent, agent.wrap_env(base)


def filled(agent, env, steps=40):
    env.set_seed(0)
    frames = env.rollout(steps, agent.policy, break_when_any_done=False)
    agent.extend(frames)
    return frames


def grads(params):
    return [p.grad for p in params]


@pytest.mark.parametrize("level", ["low", "high"])
def test_td3_gradients_finite_and_nonzero(level):
    agent, env = small_agent()
    filled(agent, env)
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
    agent, _ = small_agent()
    assert agent.low_updater.loss.tensor_keys.reward == "intrinsic_reward"
    assert agent.high_updater.loss.tensor_keys.action == "goal"


def test_actor_updates_are_delayed():
    agent, env = small_agent()
    filled(agent, env)
    actor = agent.low_actor
    before = [p.detach().clone() for p in actor.parameters()]
    agent.low_updater.step(agent.low_buffer.sample())  # update 0: actor steps
    mid = [p.detach().clone() for p in actor.parameters()]
    agent.low_updater.step(agent.low_buffer.sample())  # update 1: critic only
    after = [p.detach().clone() for p in actor.parameters()]
    assert any(not torch.equal(a, b) for a, b in zip(before, mid, strict=False))
    assert all(torch.equal(a, b) for a, b in zip(mid, after, strict=False))


def test_segments_reach_the_high_buffer_and_get_corrected():
    agent, env = small_agent()
    filled(agent, env, steps=40)  # 4 envs x 40 steps, c = 5 -> 32 complete segments
    assert len(agent.high_buffer) == 32
    batch = agent.high_buffer.sample()
    assert ("correction", "index") in batch.keys(True)
    assert batch["goal"].shape == (16, 2)
    assert (batch["goal"].abs() <= 5).all()


def test_update_returns_both_levels_metrics():
    agent, env = small_agent()
    filled(agent, env)
    metrics = agent.update(low_updates=3, high_updates=2)
    for k in ("train/low_loss_qvalue", "train/low_loss_actor", "train/high_loss_qvalue",
              "train/high_relabel_fraction"):
        assert k in metrics and torch.isfinite(torch.tensor(metrics[k]))


def test_accepts_another_torchrl_loss():
    agent, env = small_agent(low_loss=lambda a, q, spec: DDPGLoss(a, q),
                             high_loss=lambda a, q, spec: DDPGLoss(a, q))
    filled(agent, env)
    metrics = agent.update(low_updates=2, high_updates=2)
    assert "train/low_loss_value" in metrics and "train/high_loss_value" in metrics


def test_without_correction_goals_are_kept():
    agent, env = small_agent(correction=False)
    filled(agent, env)
    batch = agent.high_buffer.sample()
    assert ("correction", "index") not in batch.keys(True)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(c=0), "c must be a positive int"),
        (dict(goal=GoalSpace(dims=[0, 2], low=[-5, -5], high=[5, 5])), "goal_dims"),
        (dict(high_keys=("observation", "nope")), "high_keys"),
        (dict(low_observation_dims=[7]), "low_observation_dims"),
        (dict(observation_key="nope"), "observation_key"),
        (dict(action_key="nope"), "action_key"),
    ],
)
def test_bad_input_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        small_agent(**kwargs)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: GoalSpace(dims=[0, 1], low=[-5], high=[5]), "one bound per goal dim"),
        (lambda: GoalSpace(dims=[0, 1], low=[5, 5], high=[-5, -5]), "low must be < high"),
        (lambda: GoalSpace(dims=[], low=[], high=[]), "at least one"),
        (lambda: TD3Settings(batch_size=0), "batch_size"),
        (lambda: TD3Settings(policy_delay=1.5), "policy_delay"),
        (lambda: TD3Settings(num_cells=(16, 0)), "num_cells"),
        (lambda: TD3Settings(actor_lr=-1.0), "actor_lr"),
    ],
)
def test_bad_settings_raise_at_construction(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_specs_must_be_composites():
    base = PointNavEnv(batch_size=[2])
    goal = GoalSpace(dims=[0, 1], low=[-5, -5], high=[5, 5])
    with pytest.raises(TypeError, match="observation_spec must be a Composite"):
        make_hiro(base.full_observation_spec["observation"], base.full_action_spec, goal)
    with pytest.raises(TypeError, match="goal must be a GoalSpace"):
        make_hiro(base.full_observation_spec, base.full_action_spec, ([0, 1], [-5, -5], [5, 5]))


class _LossWithoutReward(DDPGLoss):
    """A loss whose set_keys accepts no reward key (it would train on the env's reward)."""

    @dataclasses.dataclass
    class _AcceptedKeys:
        state_action_value: str = "state_action_value"
        priority: str = "td_error"
        done: str = "done"
        terminated: str = "terminated"
        priority_weight: str = "priority_weight"


def test_low_loss_without_a_reward_key_is_refused():
    with pytest.raises(ValueError, match="no 'reward' key.*intrinsic_reward"):
        small_agent(low_loss=lambda a, q, spec: _LossWithoutReward(a, q))


def test_is_a_declared_dataclass_without_an_env():
    agent, env = small_agent()
    fields = {f.name for f in dataclasses.fields(HIRO)}
    assert {"policy", "low_actor", "high_actor", "low_updater", "high_updater", "low_buffer",
            "high_buffer", "segments", "make_transforms"} <= fields
    assert "env" not in fields
    assert isinstance(agent, HIRO)
    # The transforms factory pickles (worker processes build their envs with it).
    rebuilt = pickle.loads(pickle.dumps(agent.make_transforms))()
    names = [type(t).__name__ for t in rebuilt]
    assert names == ["StepCounter", "GoalTransition", "IntrinsicReward"]
    assert env.full_observation_spec["goal"].shape == (4, 2)


def test_td3_settings_reach_both_levels():
    td3 = TD3Settings(num_cells=(8,), actor_lr=3e-3, critic_lr=2e-3, batch_size=8,
                      buffer_size=50, policy_delay=3)
    agent, _ = small_agent(td3=td3)
    for updater in (agent.low_updater, agent.high_updater):
        assert updater.actor_optim.param_groups[0]["lr"] == 3e-3
        assert updater.critic_optim.param_groups[0]["lr"] == 2e-3
        assert updater.policy_delay == 3
    assert agent.low_buffer.storage.max_size == 50 and agent.batch_size == 8
    hidden = [m.out_features for m in agent.low_actor.modules() if isinstance(m, torch.nn.Linear)]
    assert hidden == [8, 2]


def test_state_dict_round_trip():
    agent, env = small_agent()
    filled(agent, env)
    agent.update(low_updates=2, high_updates=2)
    other, _ = small_agent()
    other.load_state_dict(agent.state_dict())
    for a, b in zip(agent.low_actor.parameters(), other.low_actor.parameters(), strict=False):
        assert torch.equal(a, b)
    assert len(other.low_buffer) == len(agent.low_buffer)
    assert other.low_updater.num_updates == agent.low_updater.num_updates


@pytest.mark.parametrize("level", ["low", "high"])
def test_non_finite_loss_raises_before_any_parameter_moves(level):
    agent, env = small_agent()
    filled(agent, env)
    updater = getattr(agent, f"{level}_updater")
    batch = getattr(agent, f"{level}_buffer").sample()
    reward_key = ("next", "intrinsic_reward") if level == "low" else ("next", "reward")
    batch[reward_key] = torch.full_like(batch[reward_key], float("nan"))
    before = {k: v.detach().clone() for k, v in updater.loss.state_dict().items()}
    with pytest.raises(FloatingPointError, match="non-finite loss at update 0"):
        updater.step(batch)  # update 0 would step the actor, the critic and the targets
    after = updater.loss.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # targets included
    assert updater.num_updates == 0
    assert not updater.critic_optim.state and not updater.actor_optim.state
