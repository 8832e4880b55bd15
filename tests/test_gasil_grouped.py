"""GASIL's pieces on per-agent data: a group sub-tensordict with batch [*B, n_agents], keys such as
("agents", "observation"), shared done and team reward at the root. Hand-made TensorDicts, and
TorchRL's NestedCountingEnv for the env transform's specs."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.testing.mocking_classes import NestedCountingEnv

from torchrl_hrl.data.trajectory_buffer import TopKTrajectoryBuffer
from torchrl_hrl.gasil import (
    DiscriminatorSettings,
    DiscriminatorUpdater,
    ExpertPairs,
    make_imitation_reward,
)
from torchrl_hrl.modules.discriminator import Discriminator
from torchrl_hrl.transforms.discriminator_reward import DiscriminatorReward

torch.set_num_threads(1)

OBS, ACT = ("agents", "observation"), ("agents", "action")
N = 3


def grouped(n, obs=None, act=None, team_reward=None, agent_reward=None):
    """A [n] batch of transitions of N agents: observation [n, N, 2], action [n, N, 1]."""
    td = TensorDict(
        {
            OBS: torch.zeros(n, N, 2) if obs is None else obs,
            ACT: torch.zeros(n, N, 1) if act is None else act,
        },
        batch_size=[n],
    )
    nxt = TensorDict({"done": torch.zeros(n, 1, dtype=torch.bool)}, batch_size=[n])
    if team_reward is not None:
        nxt["reward"] = team_reward
    if agent_reward is not None:
        nxt["agents", "reward"] = agent_reward
    td["next"] = nxt
    return td


# ---------------------------------------------------------------------- the discriminator
def test_shared_discriminator_with_an_agent_index_tells_agents_apart():
    torch.manual_seed(0)
    disc = Discriminator(2, 1, num_cells=(8,), n_agents=N, observation_key=OBS, action_key=ACT)
    plain = Discriminator(2, 1, num_cells=(8,), observation_key=OBS, action_key=ACT)
    assert disc.out_keys == [("agents", "d_logits"), ("agents", "d_logit")]
    td = disc(grouped(4))  # every agent sees the same pair
    z = td["agents", "d_logit"]
    assert z.shape == (4, N, 1) and not torch.allclose(z[:, 0], z[:, 1])
    z_plain = plain(grouped(4))["agents", "d_logit"]
    assert torch.equal(z_plain[:, 0], z_plain[:, 1])  # without the index the agents are one
    # One network: the index adds N inputs to the first layer, nothing per agent.
    assert (
        sum(p.numel() for p in disc.parameters())
        == sum(p.numel() for p in plain.parameters()) + 8 * N
    )


def test_one_discriminator_per_agent_has_independent_parameters():
    torch.manual_seed(0)
    disc = Discriminator(
        2, 1, num_cells=(8,), n_agents=N, share_params=False, observation_key=OBS, action_key=ACT
    )
    data = grouped(5, obs=torch.randn(5, N, 2), act=torch.randn(5, N, 1))
    before = disc(data.clone())["agents", "d_logit"]
    with torch.no_grad():
        for p in disc.parameters():  # stacked per agent: entry 1 is agent 1's network
            p[1].add_(1.0)
    after = disc(data.clone())["agents", "d_logit"]
    assert torch.equal(before[:, 0], after[:, 0]) and torch.equal(before[:, 2], after[:, 2])
    assert not torch.allclose(before[:, 1], after[:, 1])
    other = Discriminator(2, 1, num_cells=(8,), n_agents=N, share_params=False, observation_key=OBS,
                          action_key=ACT)
    other.load_state_dict(disc.state_dict())  # what a checkpoint holds
    assert torch.equal(other(data.clone())["agents", "d_logit"], after)


def test_agent_dim_is_checked():
    disc = Discriminator(2, None, n_agents=N, observation_key=OBS)
    with pytest.raises(ValueError, match="n_agents=3"):
        disc.logit(torch.zeros(4, 2, 2))
    with pytest.raises(ValueError, match="needs n_agents"):
        Discriminator(2, None, share_params=False)
    with pytest.raises(ValueError, match="n_agents"):
        Discriminator(2, None, n_agents=0)


def flipped_pairs(n, gen, expert: bool):
    """Agent 0's (and 2's) expert observations sit at +2, agent 1's at -2; the policy's opposite."""
    sign = torch.tensor([1.0, -1.0, 1.0]).view(1, N, 1) * (1.0 if expert else -1.0)
    return grouped(
        n, obs=2.0 * sign + torch.randn(n, N, 2, generator=gen), act=torch.zeros(n, N, 1)
    )


@pytest.mark.parametrize("mode", ["shared", "index", "per_agent"])
def test_updater_trains_per_agent_scores(mode):
    """The sides are told apart only agent by agent: a model blind to the agent cannot do it."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    kwargs = {
        "shared": {},
        "index": {"n_agents": N},
        "per_agent": {"n_agents": N, "share_params": False},
    }[mode]
    disc = Discriminator(2, 1, num_cells=(16,), observation_key=OBS, action_key=ACT, **kwargs)
    upd = DiscriminatorUpdater(disc, lr=1e-2, num_updates=150, batch_size=64, generator=gen)
    m = upd.step(flipped_pairs(256, gen, expert=False), flipped_pairs(256, gen, expert=True))
    if (
        mode == "shared"
    ):  # blind to the agent, 2/3 is the best accuracy there is (two agents of three agree)
        assert m["train/d_accuracy"] < 0.75
    else:
        assert m["train/d_accuracy"] > 0.95


# ---------------------------------------------------------------------- the reward
def logit_of_first_entry():
    """A stand-in per-agent discriminator: agent i's logit is its first observation entry."""
    from tensordict.nn import TensorDictModule

    return TensorDictModule(lambda s: s[..., :1], in_keys=[OBS], out_keys=[("agents", "d_logit")])


def test_reward_keys_follow_the_group_and_a_team_reward_goes_to_every_agent():
    obs = torch.tensor([[[0.0, 0], [1, 0], [-1, 0]], [[2.0, 0], [0, 0], [0, 0]]])  # [2, N, 2]
    per_agent = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]).unsqueeze(-1)
    t = DiscriminatorReward(
        logit_of_first_entry(), form="logit", coef=0.5, logit_key=("agents", "d_logit")
    )
    assert t.reward_key == ("agents", "reward") and t.out_key == ("agents", "shaped_reward")
    out = t(grouped(2, obs=obs, agent_reward=per_agent))
    torch.testing.assert_close(
        out["next", "agents", "shaped_reward"], per_agent + 0.5 * obs[..., :1]
    )
    team = DiscriminatorReward(
        logit_of_first_entry(),
        form="logit",
        coef=0.5,
        reward_key="reward",
        logit_key=("agents", "d_logit"),
        imitation_key=("agents", "imitation_reward"),
    )
    out = team(grouped(2, obs=obs, team_reward=torch.tensor([[10.0], [20.0]])))
    expected = torch.tensor([[10.0], [20.0]]).unsqueeze(1) + 0.5 * obs[..., :1]  # [2, N, 1]
    torch.testing.assert_close(out["next", "agents", "shaped_reward"], expected)
    torch.testing.assert_close(out["next", "agents", "imitation_reward"], obs[..., :1])
    assert out["next", "reward"].shape == (2, 1)  # the team reward is left as it was


def test_centering_is_per_agent():
    obs = torch.stack(
        [torch.tensor([[0.0, 0], [5, 0], [-3, 0]]), torch.tensor([[2.0, 0], [7, 0], [-1, 0]])]
    )
    t = DiscriminatorReward(
        logit_of_first_entry(),
        form="logit",
        center=True,
        logit_key=("agents", "d_logit"),
        imitation_key=("agents", "r_imit"),
    )
    r = t(grouped(2, obs=obs, agent_reward=torch.zeros(2, N, 1)))["next", "agents", "r_imit"]
    torch.testing.assert_close(r.squeeze(-1), torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))


@pytest.mark.parametrize("nest_reward", [True, False], ids=["agent_reward", "team_reward"])
@pytest.mark.parametrize("serial", [False, True], ids=["single", "serial"])
def test_env_transform_specs_on_a_grouped_env(nest_reward, serial):
    """("data", "states") of [*B, 3, 1] per agent; the reward per agent or at the root."""

    def make():
        return NestedCountingEnv(nest_reward=nest_reward, nested_dim=3, batch_size=[2])

    base = SerialEnv(2, make) if serial else make()
    torch.manual_seed(0)
    disc = Discriminator(
        1,
        1,
        num_cells=(8,),
        n_agents=3,
        observation_key=("data", "states"),
        action_key=("data", "action"),
    )
    env = TransformedEnv(
        base,
        DiscriminatorReward(
            disc, reward_key=base.reward_key, imitation_key=("data", "imitation_reward")
        ),
    )
    check_env_specs(env)
    td = env.rollout(3)
    batch = (2, 2) if serial else (2,)
    assert td["next", "data", "shaped_reward"].shape == (*batch, 3, 3, 1)  # [*B, T, agents, 1]
    assert (td["next", "data", "imitation_reward"] > 0).all()  # -log D_p


# ---------------------------------------------------------------------- the good-trajectory buffer
def two_agent_episodes():
    """Three 2-step episodes the agents' returns rank differently; the team reward is their sum."""
    agent = torch.tensor(
        [
            [[1.0], [0.0]],
            [[0.0], [0.0]],  # episode 0: agent 0 earns 1, agent 1 earns 0
            [[0.0], [5.0]],
            [[0.0], [0.0]],  # episode 1: 0 and 5
            [[2.0], [1.0]],
            [[0.0], [1.0]],
        ]
    )  # episode 2: 2 and 2
    done = torch.tensor([False, True] * 3).unsqueeze(-1)
    ids = torch.tensor([0.0, 0, 1, 1, 2, 2]).view(6, 1, 1).expand(6, 2, 2)
    return TensorDict(
        {
            ("agents", "observation"): ids,
            ("next", "agents", "reward"): agent,
            ("next", "reward"): agent.sum(1),
            ("next", "done"): done,
        },
        batch_size=[6],
    )


@pytest.mark.parametrize(
    "ranking, best",
    [
        (dict(reward_key=("agents", "reward"), agent_index=0), [2.0, 1.0]),
        (dict(reward_key=("agents", "reward"), agent_index=1), [5.0, 2.0]),
        (dict(reward_key="reward"), [5.0, 4.0]),
    ],
    ids=["agent0", "agent1", "team"],
)
def test_top_k_ranks_by_the_chosen_return(ranking, best):
    buf = TopKTrajectoryBuffer(2, 2, keys=[("agents", "observation")], **ranking)
    buf.extend(two_agent_episodes())
    assert buf.returns() == best


def test_top_k_refuses_to_sum_per_agent_returns():
    buf = TopKTrajectoryBuffer(
        2, 2, keys=[("agents", "observation")], reward_key=("agents", "reward")
    )
    with pytest.raises(ValueError, match="agent_index"):
        buf.extend(two_agent_episodes())
    with pytest.raises(ValueError, match="agent_index=2"):
        TopKTrajectoryBuffer(
            2, 2, keys=[("agents", "observation")], reward_key=("agents", "reward"), agent_index=2
        ).extend(two_agent_episodes())
    with pytest.raises(ValueError, match="agent_index"):
        TopKTrajectoryBuffer(2, 2, agent_index=-1)


# ---------------------------------------------------------------------- the assembled component
def test_imitation_reward_component_on_grouped_specs():
    from torchrl.data import Bounded, Composite, Unbounded

    obs_spec = Composite(
        agents=Composite(observation=Unbounded(shape=(4, N, 2)), shape=(4, N)), shape=(4,)
    )
    act_spec = Composite(
        agents=Composite(action=Bounded(-1.0, 1.0, shape=(4, N, 1)), shape=(4, N)), shape=(4,)
    )
    gen = torch.Generator().manual_seed(0)
    experts = flipped_pairs(64, gen, expert=True).exclude("next")
    torch.manual_seed(0)
    imitation = make_imitation_reward(
        obs_spec,
        act_spec,
        ExpertPairs(experts),
        reward_key=("agents", "reward"),
        out_key=("agents", "shaped_reward"),
        imitation_key=("agents", "imitation_reward"),
        observation_key=OBS,
        action_key=ACT,
        discriminator=DiscriminatorSettings(
            num_cells=(16,), lr=1e-2, num_updates=100, batch_size=32, n_agents=N, share_params=False
        ),
    )
    assert imitation.discriminator.n_agents == N and not imitation.discriminator.share_params
    batch = flipped_pairs(64, gen, expert=False)
    batch["next", "agents", "reward"] = torch.zeros(64, N, 1)
    metrics = imitation.update(batch)
    assert metrics["train/d_accuracy"] > 0.95
    imitation.shape_reward(batch)
    assert batch["next", "agents", "shaped_reward"].shape == (64, N, 1)
    expert_like = flipped_pairs(64, gen, expert=True)
    expert_like["next", "agents", "reward"] = torch.zeros(64, N, 1)
    imitation.shape_reward(expert_like)
    assert (
        expert_like["next", "agents", "imitation_reward"].mean()
        > batch["next", "agents", "imitation_reward"].mean()
    )
