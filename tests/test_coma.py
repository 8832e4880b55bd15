"""COMALoss, its counterfactual critic and advantage, and its exploration floor."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import OneHotCategorical, ProbabilisticActor
from torchrl.objectives import HardUpdate, SoftUpdate

from torchrl_hrl.objectives.coma import (
    COMALoss,
    EpsilonFloorSoftmax,
    counterfactual_advantage,
    make_coma_critic,
)

torch.set_num_threads(1)
pytestmark = pytest.mark.filterwarnings("ignore:No target network updater")


class TableActor(nn.Module):
    """Logits from a per-agent table, whatever the observation: a policy set by hand."""

    def __init__(self, logits: torch.Tensor):
        super().__init__()
        self.logits = nn.Parameter(logits.clone())

    def forward(self, observation):
        return self.logits.expand(*observation.shape[:-1], -1)


class TableCritic(nn.Module):
    """``scale * q``, ``q`` read from the batch: a critic whose values the test decides."""

    def __init__(self):
        super().__init__()
        self.scale = nn.Parameter(torch.ones(()))

    def forward(self, q, action):
        return self.scale * q


def table_loss(logits: torch.Tensor, **kwargs) -> COMALoss:
    actor = TensorDictModule(TableActor(logits), [("agents", "observation")],
                             [("agents", "logits")])
    critic = TensorDictModule(TableCritic(), [("agents", "q"), ("agents", "action")],
                              [("agents", "action_value")])
    return COMALoss(actor, critic, **kwargs)


def rows(q, action, reward, done, terminated=None, **root) -> TensorDict:
    """A batch ``[*B, T]`` from per-agent ``q``, one-hot ``action`` and root flags ``[*B, T]``."""
    batch = reward.shape
    terminated = done if terminated is None else terminated
    agents = TensorDict(q=q, action=action, observation=torch.zeros(*q.shape[:-1], 1),
                        batch_size=q.shape[:-1])
    nxt = TensorDict(reward=reward.unsqueeze(-1), done=done.unsqueeze(-1),
                     terminated=terminated.unsqueeze(-1), batch_size=batch)
    return TensorDict(agents=agents, next=nxt, **root, batch_size=batch)


def random_rows(n_rows=4, steps=3, n_agents=2, n_actions=3, obs_dim=4, state_dim=5, seed=0):
    gen = torch.Generator().manual_seed(seed)
    done = torch.zeros(n_rows, steps, dtype=torch.bool)
    done[:, -1] = True
    agents = TensorDict(
        observation=torch.randn(n_rows, steps, n_agents, obs_dim, generator=gen),
        action=torch.eye(n_actions)[torch.randint(n_actions, (n_rows, steps, n_agents),
                                                  generator=gen)],
        batch_size=[n_rows, steps, n_agents])
    nxt = TensorDict(reward=torch.randn(n_rows, steps, 1, generator=gen), done=done[..., None],
                     terminated=done[..., None].clone(), batch_size=[n_rows, steps])
    return TensorDict(agents=agents, state=torch.randn(n_rows, steps, state_dim, generator=gen),
                      next=nxt, batch_size=[n_rows, steps])


def mlp_loss(n_agents=2, n_actions=3, obs_dim=4, state_dim=5, **kwargs) -> COMALoss:
    actor = TensorDictModule(nn.Linear(obs_dim, n_actions), [("agents", "observation")],
                             [("agents", "logits")])
    critic = make_coma_critic(n_agents, n_actions, obs_dim, state_key="state",
                              state_dim=state_dim, num_cells=(16,))
    return COMALoss(actor, critic, **kwargs)


# ---------------------------------------------------------------- the advantage
def test_advantage_by_hand():
    q = torch.tensor([[1.0, 2.0, 4.0], [0.0, 3.0, -3.0]])
    probs = torch.tensor([[0.2, 0.3, 0.5], [0.6, 0.2, 0.2]])
    action = torch.eye(3)[[2, 1]]
    # agent 0: 4 - (0.2 + 0.6 + 2.0); agent 1: 3 - (0 + 0.6 - 0.6)
    expected = torch.tensor([[1.2], [3.0]])
    torch.testing.assert_close(counterfactual_advantage(q, probs, action), expected)

    loss = table_loss(probs.log(), gamma=0.9)
    one_step = rows(q.reshape(1, 1, 2, 3), action.reshape(1, 1, 2, 3), torch.zeros(1, 1),
                    torch.ones(1, 1, dtype=torch.bool))
    out = loss(one_step)
    by_hand = -(math.log(0.5) * 1.2 + math.log(0.2) * 3.0) / 2
    torch.testing.assert_close(out["loss_actor"], torch.tensor(by_hand))


@settings(max_examples=50, deadline=None)
@given(n_actions=st.integers(2, 6), n_agents=st.integers(1, 4), seed=st.integers(0, 2**16))
def test_counterfactual_baseline_has_zero_expected_advantage(n_actions, n_agents, seed):
    gen = torch.Generator().manual_seed(seed)
    q = torch.randn(n_agents, n_actions, generator=gen, dtype=torch.float64) * 10
    probs = torch.rand(n_agents, n_actions, generator=gen, dtype=torch.float64).softmax(-1)
    # the advantage of every alternative action u' of every agent, weighted by pi(u')
    every_action = torch.eye(n_actions, dtype=torch.float64)[:, None, :].expand(-1, n_agents, -1)
    advantages = counterfactual_advantage(q, probs, every_action).squeeze(-1)  # [u', n]
    expected = (probs.T * advantages).sum(0)
    torch.testing.assert_close(expected, torch.zeros(n_agents, dtype=torch.float64))


# ---------------------------------------------------------------- the critic
def test_batched_critic_equals_a_loop_over_agents():
    n, n_actions, obs_dim, state_dim = 3, 4, 2, 5
    critic = make_coma_critic(n, n_actions, obs_dim, state_key="state", state_dim=state_dim,
                              num_cells=(16,))
    torch.manual_seed(0)
    state, obs = torch.randn(6, state_dim), torch.randn(6, n, obs_dim)
    action = torch.eye(n_actions)[torch.randint(n_actions, (6, n))]
    td = TensorDict(state=state, agents=TensorDict(observation=obs, action=action,
                                                   batch_size=[6, n]), batch_size=[6])
    batched = critic(td)["agents", "action_value"]
    assert batched.shape == (6, n, n_actions)
    for a in range(n):
        others = action.clone()
        others[:, a] = 0
        agent_id = torch.eye(n)[a].expand(6, n)
        row = torch.cat([state, others.flatten(-2), agent_id, obs[:, a]], -1)
        torch.testing.assert_close(batched[:, a], critic.module.mlp(row))


def test_joint_observation_when_there_is_no_state():
    critic = make_coma_critic(2, 3, 4, num_cells=(8,))
    td = random_rows().exclude("state")[:, 0]
    base = critic(td.clone())["agents", "action_value"]
    td["agents", "observation"][:, 1] += 1.0
    moved = critic(td)["agents", "action_value"]
    # agent 0's row sees agent 1's observation through the joint observation
    assert not torch.allclose(base[:, 0], moved[:, 0])


def test_own_action_does_not_change_own_row():
    critic = make_coma_critic(2, 3, 4, state_key="state", state_dim=5, num_cells=(16,))
    td = random_rows()[:, 0]
    base = critic(td.clone())["agents", "action_value"]
    td["agents", "action"][:, 0] = torch.eye(3)[(td["agents", "action"][:, 0].argmax(-1) + 1) % 3]
    moved = critic(td)["agents", "action_value"]
    torch.testing.assert_close(moved[:, 0], base[:, 0])
    assert not torch.allclose(moved[:, 1], base[:, 1]), "agent 1 must see agent 0's action"


def test_critic_refuses_a_state_without_its_size():
    with pytest.raises(ValueError, match="state_dim"):
        make_coma_critic(2, 3, 4, state_key="state")


# ---------------------------------------------------------------- the critic's targets
def test_td_lambda_targets_by_hand():
    """One row: an episode terminated at step 2, then one cut by the row's end at step 4."""
    gamma, lmbda = 0.9, 0.5
    q = torch.tensor([[1.0, 2.0], [3.0, -1.0], [0.5, 4.0], [2.0, 2.0], [-3.0, 1.0]])  # [T, n]
    action = torch.eye(3)[torch.zeros(5, 2, dtype=torch.long)]
    reward = torch.tensor([1.0, -2.0, 3.0, 0.5, 7.0])
    done = torch.tensor([False, False, True, False, False])
    batch = rows(q.unsqueeze(-1).expand(5, 2, 3)[None], action[None], reward[None], done[None])
    g2 = reward[2].expand(2)
    g1 = reward[1] + gamma * ((1 - lmbda) * q[2] + lmbda * g2)
    g0 = reward[0] + gamma * ((1 - lmbda) * q[1] + lmbda * g1)
    g3 = reward[3] + gamma * q[4]  # step 4 has no successor: its value alone
    loss = table_loss(torch.zeros(2, 3), gamma=gamma, lmbda=lmbda)
    target, trainable = loss.value_target(batch)
    assert trainable.tolist() == [[True, True, True, True, False]]
    torch.testing.assert_close(target[0, :4, :, 0], torch.stack([g0, g1, g2, g3]))
    expected = (q[:4] - torch.stack([g0, g1, g2, g3])).pow(2).mean()
    torch.testing.assert_close(loss(batch)["loss_critic"], expected)

    # TD(0): every step bootstraps from the next value alone
    target0, _ = table_loss(torch.zeros(2, 3), gamma=gamma, lmbda=0.0).value_target(batch)
    torch.testing.assert_close(target0[0, 1, :, 0], reward[1] + gamma * q[2])


def test_padded_steps_are_dropped():
    q = torch.ones(1, 4, 2, 3)
    action = torch.eye(3)[torch.zeros(1, 4, 2, dtype=torch.long)]
    reward = torch.tensor([[1.0, 2.0, float("nan"), float("nan")]])
    done = torch.zeros(1, 4, dtype=torch.bool)
    mask = torch.tensor([[True, True, False, False]])
    batch = rows(q, action, reward, done, collector=TensorDict(mask=mask, batch_size=[1, 4]))
    loss = table_loss(torch.zeros(2, 3), gamma=0.9)
    target, trainable = loss.value_target(batch)
    assert trainable.tolist() == [[True, False, False, False]]
    torch.testing.assert_close(target[0, 0, :, 0], torch.full((2,), 1.0 + 0.9))
    out = loss(batch)
    assert all(torch.isfinite(out[k]) for k in ("loss_actor", "loss_critic", "entropy"))


def test_target_critic_follows_torchrl_updaters():
    loss = mlp_loss()
    batch = random_rows()
    before = loss.value_target(batch)[0]
    with torch.no_grad():
        for p in loss.critic_network_params.values(True, True):
            p.add_(0.5)
    torch.testing.assert_close(loss.value_target(batch)[0], before)  # the target is a copy
    SoftUpdate(loss, tau=0.5).step()
    soft = loss.value_target(batch)[0]
    assert not torch.allclose(soft, before)
    HardUpdate(loss, value_network_update_interval=1).step()
    online = loss.action_values(batch)
    hard = loss.action_values(batch, target=True)
    torch.testing.assert_close(hard, online)


# ---------------------------------------------------------------- gradients and keys
def test_actor_and_critic_losses_are_separable():
    loss = mlp_loss(entropy_coeff=0.01)
    out = loss(random_rows())
    actor = list(loss.actor_network_params.values(True, True))
    critic = list(loss.critic_network_params.values(True, True))
    for name, trained, untouched in (("loss_actor", actor, critic),
                                     ("loss_critic", critic, actor)):
        grads = torch.autograd.grad(out[name], actor + critic, allow_unused=True)
        got = dict(zip(map(id, actor + critic), grads, strict=True))
        assert all(got[id(p)] is not None and got[id(p)].abs().sum() > 0 for p in trained), name
        assert all(got[id(p)] is None for p in untouched), f"{name} reaches the other network"
    assert sorted(k for k in out.keys() if k.startswith("loss_")) == sorted(
        k for k in loss.out_keys if k.startswith("loss_"))


def test_probabilistic_actor_with_epsilon_floor():
    logits = TensorDictModule(nn.Sequential(nn.Linear(4, 3), EpsilonFloorSoftmax(0.3)),
                              [("agents", "observation")], [("agents", "probs")])
    actor = ProbabilisticActor(logits, in_keys={"probs": ("agents", "probs")},
                               out_keys=[("agents", "action")],
                               distribution_class=OneHotCategorical)
    critic = make_coma_critic(2, 3, 4, state_key="state", state_dim=5, num_cells=(8,))
    loss = COMALoss(actor, critic)
    assert loss.policy_key() == ("probs", ("agents", "probs"))
    batch = random_rows()
    before = batch.clone()
    out = loss(batch)
    assert torch.isfinite(out["loss_actor"]) and out["loss_actor"].requires_grad
    torch.testing.assert_close(batch, before)  # the actor's sampled action stays out of the input


@given(epsilon=st.floats(0.0, 1.0), seed=st.integers(0, 2**16))
@settings(max_examples=30, deadline=None)
def test_epsilon_floor_is_a_distribution_with_a_floor(epsilon, seed):
    logits = torch.randn(5, 4, generator=torch.Generator().manual_seed(seed)) * 20
    probs = EpsilonFloorSoftmax(epsilon)(logits)
    torch.testing.assert_close(probs.sum(-1), torch.ones(5))
    assert (probs >= epsilon / 4 - 1e-6).all()


def test_epsilon_floor_is_saved_with_the_state_dict():
    """The annealed floor travels with the module's state (a saved policy keeps it)."""
    floor = EpsilonFloorSoftmax(0.5)
    floor.epsilon = 0.05
    fresh = EpsilonFloorSoftmax(0.5)
    fresh.load_state_dict(floor.state_dict())
    assert fresh.epsilon == pytest.approx(0.05)
    logits = torch.tensor([0.0, 100.0])
    torch.testing.assert_close(fresh(logits), floor(logits))
    with pytest.raises(ValueError, match="epsilon"):
        fresh.epsilon = 1.5
    assert fresh.epsilon == pytest.approx(0.05), "a refused epsilon changed the floor"


def test_set_keys_refuses_unknown_names():
    loss = mlp_loss()
    with pytest.raises(ValueError, match="not_a_key"):
        loss.set_keys(not_a_key="observation")
    with pytest.raises(ValueError, match="action_value"):
        loss.set_keys(action_value=("agents", "elsewhere"))


def test_group_sets_the_per_agent_keys():
    actor = TensorDictModule(nn.Linear(4, 3), [("team", "observation")], [("team", "logits")])
    critic = make_coma_critic(2, 3, 4, group="team", num_cells=(8,))
    loss = COMALoss(actor, critic, group="team")
    assert loss.tensor_keys.action == ("team", "action")
    batch = random_rows().exclude("state").rename_key_("agents", "team")
    assert torch.isfinite(loss(batch)["loss_critic"])


@pytest.mark.parametrize("kwargs, match", [
    ({"gamma": 1.5}, "gamma"), ({"lmbda": -0.1}, "lmbda"), ({"entropy_coeff": -1.0}, "entropy"),
    ({"loss_critic_type": "huber"}, "loss_critic_type"),
])
def test_bad_hyperparameters_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        mlp_loss(**kwargs)


def test_bad_modules_and_batches_refused():
    critic = make_coma_critic(2, 3, 4, num_cells=(8,))
    no_policy = TensorDictModule(nn.Linear(4, 3), [("agents", "observation")], [("agents", "x")])
    with pytest.raises(ValueError, match="probs"):
        COMALoss(no_policy, critic)
    with pytest.raises(TypeError, match="critic_network"):
        COMALoss(no_policy, nn.Linear(2, 2))
    loss = mlp_loss()
    batch = random_rows()
    with pytest.raises(ValueError, match="reward"):
        loss(batch.exclude(("next", "reward")))
    with pytest.raises(ValueError, match="state"):
        loss(batch.exclude("state"))
    per_agent_reward = batch.clone()
    per_agent_reward["next", "reward"] = torch.zeros(4, 3, 2)
    with pytest.raises(ValueError, match="team reward"):
        loss(per_agent_reward)
    with pytest.raises(ValueError, match="time dimension"):
        loss(batch[0, 0])


# ---------------------------------------------------------------- learning
#: The penalty game (Claus and Boutilier 1998): a cooperative one-step game for two agents with
#: three pure equilibria, (0, 0) and (2, 2) worth 10 and the safe (1, 1) worth 2, and penalties
#: for miscoordinating on the risky actions.
PAYOFF = torch.tensor([[10.0, 0.0, -10.0], [0.0, 2.0, 0.0], [-10.0, 0.0, 10.0]])


def train_matrix_game(seed: int, updates: int):
    """COMA on the game, each agent seeing only its id, its softmax floor annealed from 0.5 to
    0.05; returns the loss and each agent's softmax without the floor."""
    torch.manual_seed(seed)
    floor = EpsilonFloorSoftmax(0.5)
    actor = TensorDictModule(nn.Sequential(nn.Linear(2, 3), floor), [("agents", "observation")],
                             [("agents", "probs")])
    loss = COMALoss(actor, make_coma_critic(2, 3, 2, num_cells=(32,)))
    actor_opt = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=0.05)
    critic_opt = torch.optim.Adam(loss.critic_network_params.values(True, True), lr=0.05)
    episodes = 64
    agents = TensorDict(observation=torch.eye(2).expand(episodes, 1, 2, 2),
                        batch_size=[episodes, 1, 2])
    ones = torch.ones(episodes, 1, 1, dtype=torch.bool)
    for update in range(updates):
        floor.epsilon = 0.5 - 0.45 * min(1.0, update / (0.7 * updates))
        with torch.no_grad():
            probs = actor(TensorDict(agents=agents.clone(), batch_size=[episodes, 1]))
        picks = torch.distributions.Categorical(probs=probs["agents", "probs"]).sample()
        reward = PAYOFF[picks[..., 0], picks[..., 1]].unsqueeze(-1)  # the team's [E, 1, 1]
        batch = TensorDict(
            agents=agents.clone().set("action", torch.eye(3)[picks]),
            next=TensorDict(reward=reward, done=ones, terminated=ones, batch_size=[episodes, 1]),
            batch_size=[episodes, 1])
        out = loss(batch)
        critic_opt.zero_grad()
        out["loss_critic"].backward()
        critic_opt.step()
        actor_opt.zero_grad()
        out["loss_actor"].backward()
        actor_opt.step()
    with torch.no_grad():
        return loss, actor.module[0](torch.eye(2)).softmax(-1)


def is_pure_equilibrium(row: int, col: int) -> bool:
    value = PAYOFF[row, col]
    return bool((PAYOFF[:, col] <= value).all() and (PAYOFF[row, :] <= value).all())


def test_matrix_game_greedy_joint_action_is_an_equilibrium():
    _, probs = train_matrix_game(seed=0, updates=200)
    greedy = probs.argmax(-1).tolist()
    assert is_pure_equilibrium(*greedy), f"greedy joint action {greedy}, policies {probs}"
    assert (probs.max(-1).values > 0.9).all(), f"policies not settled: {probs}"


def test_same_seed_same_training():
    first, _ = train_matrix_game(seed=3, updates=15)
    second, _ = train_matrix_game(seed=3, updates=15)
    other, _ = train_matrix_game(seed=4, updates=15)
    a, b, c = (loss.state_dict() for loss in (first, second, other))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)
