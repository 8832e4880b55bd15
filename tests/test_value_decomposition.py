"""make_value_decomposition: QMIX / VDN over QMixerLoss, on one group or on merged groups."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from multiagent_util import group_specs
from tensordict import TensorDict
from torchrl.data import Categorical
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_hrl.modules.group_merge import GroupLayout, GroupMerge, GroupSplit, group_layout
from torchrl_hrl.value_decomposition import make_value_decomposition

#: Two groups of different sizes, as mpe2's speaker-listener (here 2 speakers, 1 listener).
GROUPS = {"speaker": (2, 3, 3), "listener": (1, 4, 5)}  # name -> (n_agents, obs_dim, n_actions)


def specs(groups=GROUPS, state_dim=6):
    return group_specs(groups, state_dim)


def frames(agent, rows=40, groups=GROUPS, state_dim=6, seed=0):
    """Transitions collected by ``agent.policy`` on random observations and rewards."""
    g = torch.Generator().manual_seed(seed)

    def observations():
        return {(name, "observation"): torch.randn(rows, n, d, generator=g)
                for name, (n, d, _) in groups.items()}

    td = TensorDict({**observations(), "state": torch.randn(rows, state_dim, generator=g)},
                    [rows])
    td = agent.policy(td)
    done = torch.rand(rows, 1, generator=g) < 0.2
    td["next"] = TensorDict({**observations(), "state": torch.randn(rows, state_dim, generator=g),
                             "reward": torch.randn(rows, 1, generator=g), "done": done,
                             "terminated": done}, [rows])
    return td


@pytest.mark.parametrize("mixer", ["qmix", "vdn"])
def test_policy_writes_each_groups_own_actions(mixer):
    agent = make_value_decomposition(*specs(), groups=["speaker", "listener"], mixer=mixer,
                                     num_cells=(8,))
    td = frames(agent)
    assert td["speaker", "action"].shape == (40, 2, 3)
    assert td["listener", "action"].shape == (40, 1, 5)
    for group in ("speaker", "listener"):
        assert (td[group, "action"].sum(-1) == 1).all()  # one-hot, inside the group's own actions
    assert td["agents", "observation"].shape == (40, 3, 4 + 2)  # padded, plus a group id


def test_exploration_never_picks_an_action_an_agent_lacks():
    agent = make_value_decomposition(*specs(), groups=["speaker", "listener"], eps_init=1.0,
                                     eps_end=1.0, num_cells=(8,))
    td = frames(agent, rows=500)
    assert (td["agents", "action"][:, :2, 3:] == 0).all()  # the speakers have 3 actions of 5
    assert (td["agents", "action"].sum(-1) == 1).all()


def test_greedy_policy_is_the_masked_argmax():
    agent = make_value_decomposition(*specs(), groups=["speaker", "listener"], num_cells=(8,))
    td = frames(agent)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        greedy = agent.greedy_policy(td.exclude("next").clone())
    values = greedy["agents", "action_value"]
    masked = torch.where(greedy["agents", "action_mask"], values, -torch.inf)
    assert torch.equal(greedy["agents", "action"].argmax(-1), masked.argmax(-1))


@pytest.mark.parametrize("mixer", ["qmix", "vdn"])
def test_one_update_changes_agents_and_mixer(mixer):
    torch.manual_seed(0)
    agent = make_value_decomposition(*specs(), groups=["speaker", "listener"], mixer=mixer,
                                     batch_size=16, num_cells=(8,))
    assert agent.update() == {}  # nothing stored yet
    assert agent.extend(frames(agent)) == 40
    before = {k: v.clone() for k, v in agent.loss.named_parameters()}
    metrics = agent.update()
    assert set(metrics) == {"loss", "q_tot"} and metrics["loss"] > 0
    changed = {k for k, v in agent.loss.named_parameters() if not torch.equal(v, before[k])}
    assert any("local_value" in k for k in changed)
    if mixer == "qmix":  # VDN's sum has no parameters
        assert any("mixer" in k for k in changed)


def test_hard_target_updates_copy_every_interval_steps():
    torch.manual_seed(0)
    agent = make_value_decomposition(*specs(), groups=["speaker", "listener"], batch_size=16,
                                     num_cells=(8,), target_update_interval=3)
    agent.extend(frames(agent))
    target = agent.loss.target_local_value_network_params
    online = agent.loss.local_value_network_params
    copies = []
    for step in range(1, 8):
        before = target.clone()
        agent.update()
        if (target == online).all():
            copies.append(step)
        else:
            assert (target == before).all(), f"the target moved without a copy at update {step}"
    assert copies == [3, 6]


def test_vdn_mixes_by_summing_the_chosen_values():
    agent = make_value_decomposition(*specs(), groups=["speaker", "listener"], mixer="vdn",
                                     num_cells=(8,))
    batch = agent.transitions(frames(agent))
    values = agent.qnet(batch.clone())["agents", "action_value"]
    chosen = (values * batch["agents", "action"]).sum(-1)
    torch.testing.assert_close(agent.q_tot(batch).squeeze(-1), chosen.sum(-1))


def test_state_round_trip_restores_networks_epsilon_and_buffer():
    torch.manual_seed(0)
    a = make_value_decomposition(*specs(), groups=["speaker", "listener"], batch_size=16,
                                 num_cells=(8,))
    a.extend(frames(a))
    a.update()
    b = make_value_decomposition(*specs(), groups=["speaker", "listener"], batch_size=16,
                                 num_cells=(8,))
    b.load_state_dict(a.state_dict())
    assert len(b.buffer) == len(a.buffer) == 40
    assert b.explore.eps.item() == a.explore.eps.item() < 1.0
    for (k, va), (_, vb) in zip(a.loss.named_parameters(), b.loss.named_parameters(),
                                strict=True):
        assert torch.equal(va, vb), k
    batch = a.buffer.storage[:8]
    torch.testing.assert_close(a.q_tot(batch), b.q_tot(batch))


def test_one_group_is_copied_without_padding():
    groups = {"agent": (3, 5, 4)}
    agent = make_value_decomposition(*specs(groups), groups=["agent"], num_cells=(8,))
    td = frames(agent, groups=groups)
    torch.testing.assert_close(td["agents", "observation"], td["agent", "observation"])
    assert td["agents", "action_mask"].all()


@given(sizes=st.lists(st.tuples(st.integers(1, 3), st.integers(1, 6), st.integers(2, 5)),
                      min_size=1, max_size=3), seed=st.integers(0, 2**16))
@settings(max_examples=25, deadline=None)
def test_split_inverts_merge_of_actions(sizes, seed):
    names = [f"g{i}" for i in range(len(sizes))]
    layout = GroupLayout(tuple(names), *map(tuple, zip(*sizes, strict=True)), "agents")
    g = torch.Generator().manual_seed(seed)
    td = TensorDict({(name, "action"): torch.eye(a, dtype=torch.long)[torch.randint(a, (4, n),
                                                                                       generator=g)]
                     for name, (n, _, a) in zip(names, sizes, strict=True)}, [4])
    merged = GroupMerge(layout).merge_actions(td.clone())
    assert merged["agents", "action"].shape == (4, layout.total_agents, layout.max_actions)
    assert (merged["agents", "action"] <= layout.action_mask()).all()
    back = GroupSplit(layout)(TensorDict({("agents", "action"): merged["agents", "action"]}, [4]))
    for name in names:
        assert torch.equal(back[name, "action"], td[name, "action"])


@pytest.mark.parametrize(("kwargs", "error", "match"), [
    (dict(mixer="qtran"), ValueError, "mixer must be 'qmix' or 'vdn'"),
    (dict(groups=[]), ValueError, "groups must be a non-empty list"),
    (dict(groups=["speaker", "speaker"]), ValueError, "must not repeat"),
    (dict(groups=["nobody"]), ValueError, "group 'nobody' needs"),
    (dict(merged_group="speaker"), ValueError, "merged_group 'speaker' is one of"),
    (dict(state_key="global"), ValueError, "QMIX reads the global state 'global'"),
    (dict(gamma=1.5), ValueError, "gamma must be a number in"),
    (dict(tau=0.0), ValueError, "tau must be a number in"),
    (dict(target_update_interval=0), ValueError, "target_update_interval"),
    (dict(num_cells=(0,)), ValueError, "num_cells"),
    (dict(batch_size=0), ValueError, "batch_size"),
    (dict(share_params=1), TypeError, "share_params"),
])
def test_bad_arguments_are_refused(kwargs, error, match):
    kwargs = {"groups": ["speaker", "listener"], **kwargs}
    with pytest.raises(error, match=match):
        make_value_decomposition(*specs(), **kwargs)


def test_vdn_needs_no_state_and_categorical_actions_are_refused():
    obs, act = specs()
    del obs["state"]
    make_value_decomposition(obs, act, groups=["speaker"], mixer="vdn")
    act["speaker", "action"] = Categorical(3, shape=(2,))
    with pytest.raises(ValueError, match="must be OneHot"):
        group_layout(obs, act, ["speaker"])


def test_frames_missing_the_team_reward_are_refused():
    agent = make_value_decomposition(*specs(), groups=["speaker", "listener"], num_cells=(8,))
    td = frames(agent)
    del td["next", "reward"]
    with pytest.raises(ValueError, match="frames lack"):
        agent.extend(td)
    assert len(agent.buffer) == 0
