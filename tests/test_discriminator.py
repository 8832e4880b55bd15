"""Discriminator + DiscriminatorUpdater (TorchRL's GAILLoss): separation on a toy, GP, obs-only, nested keys."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_hrl.gasil import DiscriminatorUpdater
from torchrl_hrl.modules.discriminator import Discriminator
from torchrl_hrl.transforms.discriminator_reward import DiscriminatorReward

torch.set_num_threads(1)


def expert_policy(obs):
    """The toy expert: a fixed nonlinear map s -> a in [-1, 1]^2."""
    return torch.stack([torch.tanh(2 * obs[:, 0] - obs[:, 1]), torch.sin(3 * obs[:, 2])], -1)


def toy_pairs(n, gen, expert: bool):
    obs = torch.randn(n, 3, generator=gen)
    act = expert_policy(obs) if expert else 2 * torch.rand(n, 2, generator=gen) - 1
    return TensorDict(observation=obs, action=act, batch_size=[n])


def test_separates_expert_from_random_pairs_on_held_out_data():
    """Same states, different actions: only the (s, a) relation tells them apart."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    disc = Discriminator(3, 2, num_cells=(64, 64))
    upd = DiscriminatorUpdater(disc, lr=3e-3, num_updates=300, batch_size=128, generator=gen)
    before = disc.state_dict()["net.0.weight"].clone()
    upd.step(toy_pairs(2048, gen, expert=False), toy_pairs(2048, gen, expert=True))
    assert not torch.equal(before, disc.state_dict()["net.0.weight"])  # GAILLoss trained this module's params
    with torch.no_grad():
        e, r = toy_pairs(1000, gen, True), toy_pairs(1000, gen, False)
        d_e = torch.sigmoid(disc.logit(e["observation"], e["action"]))
        d_r = torch.sigmoid(disc.logit(r["observation"], r["action"]))
    accuracy = 0.5 * ((d_e > 0.5).float().mean() + (d_r < 0.5).float().mean()).item()
    assert accuracy > 0.85, accuracy
    # The GASIL reward -log D_p is higher on expert pairs.
    t = DiscriminatorReward(disc, reward_coef=0.0)
    for td in (e, r):
        td["next"] = TensorDict(reward=torch.zeros(1000, 1), batch_size=[1000])
    assert t(e)["next", "shaped_reward"].mean() > t(r)["next", "shaped_reward"].mean() + 0.5


def test_gradient_penalty_is_exposed_and_reported():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    disc = Discriminator(3, 2, num_cells=(16,))
    upd = DiscriminatorUpdater(disc, use_grad_penalty=True, gp_lambda=5.0, num_updates=3, batch_size=32)
    assert upd.loss.use_grad_penalty and upd.loss.gp_lambda == 5.0
    m = upd.step(toy_pairs(64, gen, False), toy_pairs(64, gen, True))
    assert m["train/gp_loss"] > 0 and m["train/d_loss"] >= m["train/gp_loss"]


def test_observation_only_discriminator_with_gradient_penalty():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(2)
    disc = Discriminator(3, None, num_cells=(32,))
    assert disc.in_keys == ["observation"] and not disc.uses_action
    upd = DiscriminatorUpdater(disc, lr=1e-2, use_grad_penalty=True, gp_lambda=0.1, num_updates=100, batch_size=64)
    expert = TensorDict(observation=torch.randn(512, 3, generator=gen) + 1.5, batch_size=[512])  # no actions
    policy = TensorDict(observation=torch.randn(512, 3, generator=gen) - 1.5, batch_size=[512])
    m = upd.step(policy, expert)
    assert m["train/d_accuracy"] > 0.9


def test_nested_per_agent_keys_are_flattened_into_the_batch():
    torch.manual_seed(0)
    obs_key, act_key = ("agents", "observation"), ("agents", "action")
    disc = Discriminator(3, 2, num_cells=(16,), observation_key=obs_key, action_key=act_key)
    upd = DiscriminatorUpdater(disc, num_updates=2, batch_size=16)
    data = TensorDict({obs_key: torch.randn(8, 4, 3), act_key: torch.randn(8, 4, 2)}, batch_size=[8])
    m = upd.step(data, data.clone())
    assert 0.0 <= m["train/d_accuracy"] <= 1.0
    out = disc(data.clone())
    assert out["agents", "d_logits"].shape == (8, 4, 1)  # the output follows the input's group
    assert disc.out_keys == [("agents", "d_logits"), ("agents", "d_logit")]


def test_same_seed_same_discriminator():
    def train(seed):
        torch.manual_seed(seed)
        gen = torch.Generator().manual_seed(seed)
        disc = Discriminator(3, 2, num_cells=(16,))
        DiscriminatorUpdater(disc, num_updates=5, batch_size=32, generator=gen).step(
            toy_pairs(64, gen, False), toy_pairs(64, gen, True))
        return disc.state_dict()["net.0.weight"]

    assert torch.equal(train(0), train(0))
    assert not torch.equal(train(0), train(1))


def test_bad_arguments_fail_clearly():
    with pytest.raises(ValueError, match="observation_dim"):
        Discriminator(0, 2)
    with pytest.raises(ValueError, match="action_dim"):
        Discriminator(3, -1)
    with pytest.raises(ValueError, match="num_cells"):
        Discriminator(3, 2, num_cells=(0,))
    with pytest.raises(ValueError, match="must all differ"):
        Discriminator(3, 2, out_key="observation")
    with pytest.raises(TypeError, match="observation_key"):
        Discriminator(3, 2, observation_key=5)
    with pytest.raises(ValueError, match="observation_dim=3"):
        Discriminator(3, 2).logit(torch.zeros(1, 4), torch.zeros(1, 2))
    with pytest.raises(TypeError, match="Discriminator"):
        DiscriminatorUpdater(torch.nn.Linear(2, 1))
    with pytest.raises(ValueError, match="lr"):
        DiscriminatorUpdater(Discriminator(3, 2), lr=0.0)
    with pytest.raises(KeyError, match="action"):
        DiscriminatorUpdater(Discriminator(3, 2)).step(
            TensorDict(observation=torch.zeros(4, 3), batch_size=[4]),
            TensorDict(observation=torch.zeros(4, 3), action=torch.zeros(4, 2), batch_size=[4]))
