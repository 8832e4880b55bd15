"""make_hiro with stochastic (TanhNormal) actors, so that SACLoss runs at either level."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import AdditiveGaussianModule, ProbabilisticActor
from torchrl.objectives import REDQLoss, SACLoss

from torchrl_hrl.envs import PointNavEnv
from torchrl_hrl.hiro import GoalSpace, TD3Settings, make_hiro, sac_loss_factory
from torchrl_hrl.modules import GoalRefresh

C, BOUND = 10, 3.0


def point_hiro(base: PointNavEnv, **kwargs):
    settings = kwargs.pop("td3", TD3Settings(num_cells=(16,), batch_size=16))
    return make_hiro(base.full_observation_spec, base.full_action_spec,
                     GoalSpace(dims=[0, 1], low=[-BOUND, -BOUND], high=[BOUND, BOUND]), c=C,
                     high_keys=("observation", "target"), td3=settings, **kwargs)


def sac_both(base: PointNavEnv, **kwargs):
    return point_hiro(base, low_actor_kind="tanh_normal", high_actor_kind="tanh_normal",
                      low_loss=sac_loss_factory(0.1), high_loss=sac_loss_factory(0.1), **kwargs)


class FixedGoals(nn.Module):
    """A stand-in high level: one fixed random relative goal per env, |g| <= BOUND per axis."""

    def __init__(self, n: int):
        super().__init__()
        generator = torch.Generator().manual_seed(123)
        self.register_buffer("goals", (2 * torch.rand(n, 2, generator=generator) - 1) * BOUND)

    def forward(self, observation):
        return self.goals.clone()


def intrinsic_return(agent, n: int = 64) -> float:
    """Mean intrinsic return of the deterministic low level over c steps towards fixed goals
    from spread starts (an agent that stands still gets about -23)."""
    env = agent.wrap_env(PointNavEnv(batch_size=[n], start_noise=4.0))
    env.set_seed(123)
    high = TensorDictModule(FixedGoals(n), in_keys=["observation"], out_keys=["goal"])
    policy = TensorDictSequential(GoalRefresh(high, C), agent.low_actor)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        td = env.rollout(C, policy, break_when_any_done=False)
    return td["next", "intrinsic_reward"].sum(1).mean().item()


def test_sac_at_both_levels_improves_the_low_level():
    """2,000 frames with SACLoss at both levels. Measured gains of the intrinsic return (seeds
    0, 1, 2): 17.0, 11.2, 13.5 (from about -22 to about -8); the threshold leaves half of the
    smallest as headroom."""
    torch.manual_seed(0)
    base = PointNavEnv(batch_size=[8])
    agent = sac_both(base, td3=TD3Settings(num_cells=(64, 64), actor_lr=1e-3, batch_size=64,
                                           policy_delay=1))
    before = intrinsic_return(agent)
    env = agent.wrap_env(base)
    env.set_seed(0)
    collector = Collector(env, agent.policy, frames_per_batch=400, total_frames=2_000,
                          auto_register_policy_transforms=False)
    metrics = {}
    for batch in collector:
        added = agent.extend(batch)
        metrics = agent.update(low_updates=50, high_updates=added)
    collector.shutdown()
    after = intrinsic_return(agent)
    assert {"train/low_loss_alpha", "train/high_loss_alpha"} <= set(metrics)
    assert after - before >= 6.0, (before, after)


def test_tanh_normal_levels_sample_when_exploring_and_are_deterministic_otherwise():
    torch.manual_seed(0)
    base = PointNavEnv(batch_size=[32])
    agent = sac_both(base)
    assert isinstance(agent.low_actor, ProbabilisticActor)
    assert isinstance(agent.high_actor, ProbabilisticActor)
    assert (agent.low_actor_kind, agent.high_actor_kind) == ("tanh_normal", "tanh_normal")
    # No additive noise: the distributions are the exploration.
    assert not any(isinstance(m, AdditiveGaussianModule) for m in agent.policy.modules())
    td = agent.wrap_env(base).reset()

    def act(kind):
        with set_exploration_type(kind), torch.no_grad():
            out = agent.policy(td.clone())
        return out["goal"], out["action"]

    goal_a, action_a = act(ExplorationType.DETERMINISTIC)
    goal_b, action_b = act(ExplorationType.DETERMINISTIC)
    assert torch.equal(goal_a, goal_b) and torch.equal(action_a, action_b)
    goal_r, action_r = act(ExplorationType.RANDOM)
    assert not torch.equal(goal_r, goal_a) and not torch.equal(action_r, action_a)
    assert goal_r.abs().max() <= BOUND and action_r.abs().max() <= 1.0


def test_the_correction_scores_the_stochastic_low_actors_deterministic_action():
    """Segments acted by the deterministic low level under their stored goals: every other
    candidate explains the actions worse, so the correction keeps the original goal. Scoring
    sampled actions instead would relabel most of them."""
    torch.manual_seed(0)
    base = PointNavEnv(batch_size=[8])
    agent = sac_both(base)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        frames = agent.wrap_env(base).rollout(50, agent.policy, break_when_any_done=False)
    assert agent.extend(frames) == 40
    batch = agent.high_buffer.sample()
    assert (batch[agent.correction_index_key] == 0).all()


@pytest.mark.parametrize("level", ["low", "high"])
@pytest.mark.parametrize("factory", [
    sac_loss_factory(),
    lambda a, q, spec: SACLoss(a, q, action_spec=spec),  # fails in TorchRL's constructor
    lambda a, q, spec: REDQLoss(a, q, action_spec=spec),  # constructs, fails at its first call
], ids=["sac_loss_factory", "SACLoss", "REDQLoss"])
def test_a_loss_needing_a_distribution_on_a_deterministic_actor_is_refused(level, factory):
    with pytest.raises(ValueError, match=f"pass {level}_actor_kind='tanh_normal'"):
        point_hiro(PointNavEnv(batch_size=[2]), **{f"{level}_loss": factory})


def test_an_unknown_actor_kind_is_refused():
    with pytest.raises(ValueError, match="low_actor_kind must be one of"):
        point_hiro(PointNavEnv(batch_size=[2]), low_actor_kind="gaussian")


def test_sac_low_level_beside_a_td3_high_level_updates_both_and_resumes():
    torch.manual_seed(0)
    base = PointNavEnv(batch_size=[4])
    kwargs = dict(low_actor_kind="tanh_normal",
                  low_loss=lambda a, q, spec: SACLoss(a, q, action_spec=spec))
    agent = point_hiro(base, **kwargs)
    frames = agent.wrap_env(base).rollout(50, agent.policy, break_when_any_done=False)
    agent.extend(frames)
    low_before = [p.detach().clone() for p in agent.low_actor.parameters()]
    high_before = [p.detach().clone() for p in agent.high_actor.parameters()]
    metrics = agent.update(low_updates=2, high_updates=2)
    assert {"train/low_loss_alpha", "train/low_loss_qvalue", "train/high_loss_qvalue"} <= set(metrics)
    assert "train/high_loss_alpha" not in metrics
    for before, params in ((low_before, agent.low_actor), (high_before, agent.high_actor)):
        assert any(not torch.equal(b, p) for b, p in zip(before, params.parameters(), strict=True))

    restored = point_hiro(base, **kwargs)
    restored.load_state_dict(agent.state_dict())
    td = agent.wrap_env(base).reset()
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        assert torch.equal(agent.policy(td.clone())["action"], restored.policy(td.clone())["action"])
    entropy_coefficients = [dict(m.named_parameters())["log_alpha"]
                            for m in (agent.low_updater.loss, restored.low_updater.loss)]
    assert torch.equal(*entropy_coefficients)
