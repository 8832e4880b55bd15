"""PPO (torchrl_hrl.ppo) and its compositions with an imitation reward (torchrl_hrl.gasil): assembly
from specs, minibatches through a ReplayBuffer, a too-small batch refused, learning a bandit,
checkpoint round trips."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_hrl.data.trajectory_buffer import TopKTrajectoryBuffer
from torchrl_hrl.envs import PointNavEnv
from torchrl_hrl.gasil import (
    DiscriminatorSettings,
    ExpertPairs,
    ImitationPPO,
    make_gail,
    make_gasil,
)
from torchrl_hrl.ppo import PPO, make_ppo, ppo_update

torch.set_num_threads(1)


def specs(obs_dim=1, act_dim=1, low=-1.0, high=1.0):
    """Observation and action Composites of an env with batch [4]."""
    obs = Composite(observation=Unbounded(shape=(4, obs_dim)), shape=(4,))
    act = Composite(action=Bounded(low=low, high=high, shape=(4, act_dim)), shape=(4,))
    return obs, act


def one_step_batch(ppo: PPO, n: int, reward_fn) -> TensorDict:
    """``n`` one-step episodes from a zero observation, rewarded by ``reward_fn(action)``."""
    td = TensorDict(observation=torch.zeros(n, 1), batch_size=[n])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        ppo.actor(td)
    done = torch.ones(n, 1, dtype=torch.bool)
    td["next"] = TensorDict(
        observation=torch.zeros(n, 1),
        reward=reward_fn(td["action"]),
        done=done,
        terminated=done.clone(),
        truncated=torch.zeros_like(done),
        batch_size=[n],
    )
    return td


def test_a_batch_smaller_than_a_minibatch_is_refused():
    """Before, ppo_update returned {} and trained nothing; now it names both sizes."""
    torch.manual_seed(0)
    ppo = make_ppo(*specs(), num_cells=(8,))
    batch = ppo.scale_reward(one_step_batch(ppo, 32, lambda a: -a))
    before = [p.clone() for p in ppo.loss.parameters()]
    with pytest.raises(ValueError, match=r"32 frames.*minibatch_size=64"):
        ppo_update(ppo, batch, epochs=1, minibatch_size=64)
    assert all(torch.equal(b, p) for b, p in zip(before, ppo.loss.parameters(), strict=True))
    assert "advantage" not in batch.keys()  # refused before GAE wrote into the batch


@pytest.mark.parametrize("n", [256, 250])
def test_each_epoch_is_one_permutation_cut_into_minibatches(n):
    """SamplerWithoutReplacement(drop_last=True): numel // minibatch_size minibatches per epoch,
    no frame twice."""
    torch.manual_seed(0)
    ppo = make_ppo(*specs(), num_cells=(8,))
    batch = ppo.scale_reward(one_step_batch(ppo, n, lambda a: -a))
    batch["frame_id"] = torch.arange(n)
    seen = []
    ppo.loss.register_forward_pre_hook(
        lambda module, args: seen.append(args[0]["frame_id"].clone())
    )
    ppo_update(ppo, batch, epochs=3, minibatch_size=64)
    per_epoch = n // 64
    assert len(seen) == 3 * per_epoch and all(ids.numel() == 64 for ids in seen)
    epochs = [torch.cat(seen[e * per_epoch : (e + 1) * per_epoch]) for e in range(3)]
    for ids in epochs:
        assert ids.unique().numel() == ids.numel() == per_epoch * 64  # no frame twice in an epoch
    assert not torch.equal(epochs[0], epochs[1])  # a fresh permutation each epoch


def test_same_generator_same_update():
    def params(seed):
        torch.manual_seed(0)
        ppo = make_ppo(*specs(), num_cells=(8,))
        batch = ppo.scale_reward(one_step_batch(ppo, 128, lambda a: -a))
        ppo_update(
            ppo, batch, epochs=2, minibatch_size=32, generator=torch.Generator().manual_seed(seed)
        )
        return torch.cat([p.detach().flatten() for p in ppo.loss.parameters()])

    assert torch.equal(params(1), params(1))
    assert not torch.equal(params(1), params(2))


def test_learns_a_one_step_bandit():
    """Reward -(a - 0.5)^2: the deterministic action moves from about 0 to 0.5."""
    torch.manual_seed(0)
    ppo = make_ppo(*specs(), num_cells=(16,), lr=1e-2)
    for _ in range(25):
        batch = ppo.scale_reward(one_step_batch(ppo, 256, lambda a: -((a - 0.5) ** 2)))
        metrics = ppo_update(ppo, batch, epochs=4, minibatch_size=64)
    assert {
        "train/loss_objective",
        "train/loss_critic",
        "train/kl_approx",
        "train/clip_fraction",
    } <= set(metrics)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        action = ppo.actor(TensorDict(observation=torch.zeros(1, 1), batch_size=[1]))[
            "action"
        ].item()
    assert abs(action - 0.5) < 0.1, action


def test_assembly_from_specs_and_bad_specs():
    obs, act = specs(obs_dim=3, act_dim=2, low=-2.0, high=2.0)
    ppo = make_ppo(obs, act, num_cells=(8,), reward_scale=0.1)
    assert (
        isinstance(ppo, PPO)
        and ppo.shaped_reward_key == "shaped_reward"
        and ppo.reward_scale == 0.1
    )
    assert ppo.device == torch.device("cpu")
    td = ppo.actor(
        TensorDict(observation=torch.zeros(5, 3), batch_size=[5])
    )  # any batch, not the env's [4]
    assert td["action"].shape == (5, 2)
    batch = TensorDict(next=TensorDict(reward=torch.ones(5, 1), batch_size=[5]), batch_size=[5])
    assert torch.equal(ppo.scale_reward(batch)["next", "shaped_reward"], torch.full((5, 1), 0.1))
    with pytest.raises(TypeError, match="observation_spec must be a Composite"):
        make_ppo(obs["observation"], act)
    with pytest.raises(ValueError, match="no entry 'obs'"):
        make_ppo(obs, act, observation_key="obs")
    with pytest.raises(TypeError, match="Bounded"):
        make_ppo(obs, Composite(action=Unbounded(shape=(4, 2)), shape=(4,)))


def test_grouped_actions_keep_per_agent_bounds_and_group_their_outputs():
    obs = Composite(
        agents=Composite(observation=Unbounded(shape=(4, 3, 2)), shape=(4, 3)), shape=(4,)
    )
    low = torch.tensor([[-1.0], [-5.0], [-1.0]]).expand(4, 3, 1)
    act = Composite(
        agents=Composite(action=Bounded(low=low, high=-low, shape=(4, 3, 1)), shape=(4, 3)),
        shape=(4,),
    )
    torch.manual_seed(0)
    ppo = make_ppo(
        obs,
        act,
        num_cells=(8,),
        observation_key=("agents", "observation"),
        action_key=("agents", "action"),
    )
    with torch.no_grad():
        for p in ppo.actor.parameters():  # a wide policy: samples reach the bounds
            if p.ndim == 1 and p.shape[0] == 1:
                p.fill_(3.0)
    td = TensorDict({("agents", "observation"): torch.randn(2000, 3, 2)}, batch_size=[2000])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = ppo.actor(td)
    assert ("agents", "loc") in td.keys(True) and "loc" not in td.keys()
    peak = td["agents", "action"].abs().amax(0).squeeze(-1)
    assert peak[0] <= 1.0 and peak[2] <= 1.0 and peak[1] > 2.0  # agent 1's bounds are [-5, 5]


def test_ppo_state_dict_round_trip():
    torch.manual_seed(0)
    ppo = make_ppo(*specs(), num_cells=(8,))
    ppo_update(
        ppo, ppo.scale_reward(one_step_batch(ppo, 64, lambda a: -a)), epochs=1, minibatch_size=32
    )
    torch.manual_seed(1)
    other = make_ppo(*specs(), num_cells=(8,))
    other.load_state_dict(ppo.state_dict())
    for a, b in zip(ppo.loss.parameters(), other.loss.parameters(), strict=True):
        assert torch.equal(a, b)
    assert (
        other.optimizer.state_dict()["state"].keys() == ppo.optimizer.state_dict()["state"].keys()
    )


# ---------------------------------------------------------------------- compositions
def env_specs():
    env = PointNavEnv(batch_size=[2], max_steps=5)
    return env, (env.observation_spec, env.full_action_spec)


def test_gasil_is_ppo_composed_with_a_top_k_buffer():
    torch.manual_seed(0)
    env, sp = env_specs()
    ppo = make_ppo(*sp, num_cells=(8,), reward_scale=0.1)
    agent = make_gasil(
        ppo,
        *sp,
        capacity=3,
        max_episode_length=5,
        alpha=0.5,
        discriminator=DiscriminatorSettings(num_cells=(8,), num_updates=2, batch_size=8),
    )
    assert isinstance(agent, ImitationPPO) and agent.ppo is ppo
    imitation = agent.imitation
    assert isinstance(imitation.demonstrations, TopKTrajectoryBuffer)
    assert imitation.reward.out_key == ppo.shaped_reward_key and imitation.reward.reward_coef == 0.1
    assert imitation.reward.coef == 0.5 and imitation.discriminator.in_keys == [
        "observation",
        "action",
    ]
    with torch.no_grad():
        first = env.rollout(3, ppo.actor)  # no episode has ended: nothing to imitate yet
    assert imitation.update(first) == {}
    imitation.shape_reward(first)
    torch.testing.assert_close(first["next", "shaped_reward"], 0.1 * first["next", "reward"])
    assert (first["next", "imitation_reward"] == 0).all()
    with torch.no_grad():
        second = env.rollout(
            5, ppo.actor, auto_reset=False, tensordict=first[..., -1]["next"].clone()
        )
    metrics = imitation.update(second)  # both episodes end at step 5: 3 + 2 steps
    assert len(imitation.demonstrations) == 2 and "train/d_loss" in metrics
    imitation.shape_reward(second)
    r_imit = second["next", "imitation_reward"]
    assert (r_imit > 0).all()  # -log D_p
    torch.testing.assert_close(
        second["next", "shaped_reward"], 0.1 * second["next", "reward"] + 0.5 * r_imit
    )
    assert ppo_update(ppo, second, epochs=1, minibatch_size=4)


def test_gail_is_ppo_composed_with_fixed_expert_pairs():
    torch.manual_seed(0)
    env, sp = env_specs()
    ppo = make_ppo(*sp, num_cells=(8,))
    demos = TensorDict(observation=torch.randn(20, 2), action=torch.rand(20, 2), batch_size=[20])
    agent = make_gail(
        ppo, *sp, demos, discriminator=DiscriminatorSettings(num_cells=(8,), num_updates=2)
    )
    assert (
        isinstance(agent.imitation.demonstrations, ExpertPairs)
        and agent.imitation.reward.reward_coef == 0.0
    )
    with torch.no_grad():
        batch = env.rollout(4, ppo.actor)
    assert "train/d_accuracy" in agent.imitation.update(batch)
    agent.imitation.shape_reward(batch)
    torch.testing.assert_close(batch["next", "shaped_reward"], batch["next", "imitation_reward"])
    with pytest.raises(ValueError, match="expert_pairs lack"):
        make_gail(ppo, *sp, TensorDict(observation=torch.zeros(3, 2), batch_size=[3]))
    with pytest.raises(TypeError, match="DiscriminatorSettings"):
        make_gail(ppo, *sp, demos, discriminator={"num_cells": (8,)})


def test_imitation_ppo_state_dict_round_trip():
    env, sp = env_specs()

    def build(seed):
        torch.manual_seed(seed)
        ppo = make_ppo(*sp, num_cells=(8,))
        return make_gasil(
            ppo,
            *sp,
            capacity=2,
            max_episode_length=5,
            discriminator=DiscriminatorSettings(num_cells=(8,), num_updates=1, batch_size=4),
        )

    agent = build(0)
    with torch.no_grad():
        batch = env.rollout(5, agent.ppo.actor)
    agent.imitation.update(batch)
    other = build(1)
    other.load_state_dict(agent.state_dict())
    assert other.imitation.demonstrations.returns() == agent.imitation.demonstrations.returns()
    for a, b in zip(
        agent.imitation.discriminator.parameters(),
        other.imitation.discriminator.parameters(),
        strict=True,
    ):
        assert torch.equal(a, b)
    for a, b in zip(agent.ppo.actor.parameters(), other.ppo.actor.parameters(), strict=True):
        assert torch.equal(a, b)
