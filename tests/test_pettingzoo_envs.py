"""make_pettingzoo_env: every name builds a TorchRL env that rolls out; bad names are refused."""

from __future__ import annotations

import warnings

import pytest
import torch
from torchrl.envs import PettingZooWrapper
from torchrl.envs.utils import check_env_specs

from torchrl_hrl.envs import (
    BatchedMatrixGameEnv,
    DirectAgentsPettingZooWrapper,
    make_pettingzoo_env,
    penalty_payoff,
    pettingzoo_env_names,
)
from torchrl_hrl.envs.pettingzoo_envs import _parallel_env


@pytest.mark.parametrize("categorical_actions", [False, True])
@pytest.mark.parametrize("name", ["climbing", "penalty"])
def test_the_matrix_games_build_and_roll_out(name, categorical_actions):
    env = make_pettingzoo_env(name, categorical_actions=categorical_actions, seed=0,
                              episode_length=2)
    assert isinstance(env, PettingZooWrapper) and env.group_map == {"agent": ["agent_0", "agent_1"]}
    td = env.rollout(2)
    assert td["next", "agent", "reward"].shape == (2, 2, 1)
    assert td["next", "done"].squeeze(-1).tolist() == [False, True]
    action_shape = (2, 2) if categorical_actions else (2, 2, 3)
    assert td["agent", "action"].shape == action_shape


def test_the_penalty_game_takes_k():
    env = make_pettingzoo_env("penalty", k=-25, categorical_actions=True)
    td = env.reset().set(("agent", "action"), torch.tensor([0, 2]))
    assert env.step(td)["next", "agent", "reward"].flatten().tolist() == [-25.0, -25.0]
    default = make_pettingzoo_env("penalty", categorical_actions=True)
    td = default.reset().set(("agent", "action"), torch.tensor([2, 0]))
    assert default.step(td)["next", "agent", "reward"].flatten().tolist() == [-100.0, -100.0]


@pytest.mark.parametrize("categorical_actions", [False, True])
def test_batched_gives_the_torch_twin(categorical_actions):
    twin = make_pettingzoo_env("penalty", batched=4, k=-50, episode_length=3, seed=1,
                               categorical_actions=categorical_actions)
    assert isinstance(twin, BatchedMatrixGameEnv) and twin.batch_size == (4,)
    assert twin.episode_length == 3 and twin.categorical_actions is categorical_actions
    torch.testing.assert_close(twin.payoff, torch.tensor(penalty_payoff(-50)))
    check_env_specs(twin)
    wrapped = make_pettingzoo_env("penalty", categorical_actions=categorical_actions)
    action = wrapped.full_action_spec.to("cpu")
    assert twin.full_action_spec == action.expand(4, *action.shape)
    assert make_pettingzoo_env("climbing", batched=(2, 3)).batch_size == (2, 3)


def test_an_mpe2_task_builds_and_rolls_out():
    env = make_pettingzoo_env("simple_spread_v4", N=2, max_cycles=5, seed=0)
    assert env.group_map == {"agent": ["agent_0", "agent_1"]}
    td = env.rollout(2)
    assert td["next", "agent", "reward"].shape == (2, 2, 1)
    assert td["agent", "action"].shape == (2, 2, 5)  # one-hot over mpe's five moves
    tag = make_pettingzoo_env("simple_tag_v4", num_good=1, num_adversaries=1, num_obstacles=0,
                              max_cycles=5, categorical_actions=True)
    assert set(tag.group_map) == {"adversary", "agent"}
    assert tag.rollout(2)["adversary", "action"].shape == (2, 1)


def test_return_state_adds_the_global_state():
    env = make_pettingzoo_env("simple_spread_v4", N=2, max_cycles=5, seed=0, return_state=True)
    td = env.rollout(2)
    assert td["state"].shape[0] == 2 and td["next", "state"].shape == td["state"].shape
    assert "state" not in make_pettingzoo_env("simple_spread_v4", N=2, max_cycles=5).reset().keys()
    with pytest.raises(ValueError, match="return_state"):
        make_pettingzoo_env("climbing", batched=2, return_state=True)


def test_predator_prey_builds_and_rolls_out():
    env = make_pettingzoo_env("predator_prey", seed=0)
    td = env.rollout(2)
    assert td.batch_size == (2,)
    assert all(td["next", group, "reward"].shape[:2] == (2, len(agents))
               for group, agents in env.group_map.items())


@pytest.mark.parametrize(("name", "kwargs"), [("predator_prey", {}),
                                            ("simple_spread_v4", dict(N=3, max_cycles=25))])
def test_the_direct_agents_wrapper_rolls_out_as_torchrl_s_own(name, kwargs):
    """Across an episode end and its reset: the same data as PettingZooWrapper's, the same agent
    lists as the wrapped env's."""
    ours = make_pettingzoo_env(name, seed=3, **kwargs)
    assert isinstance(ours, DirectAgentsPettingZooWrapper)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
        plain = PettingZooWrapper(_parallel_env(name, kwargs), categorical_actions=False, seed=3)
    assert ours.agents == ours._env.agents and ours.possible_agents == plain.possible_agents
    steps = 70 if name == "predator_prey" else 30  # past the first episode's end
    torch.manual_seed(0)
    a = ours.rollout(steps, break_when_any_done=False)
    torch.manual_seed(0)
    b = plain.rollout(steps, break_when_any_done=False)
    assert (a == b).all()


def test_the_names():
    names = pettingzoo_env_names()
    assert names[:3] == ["climbing", "penalty", "predator_prey"]
    assert {"simple_spread_v4", "simple_tag_v4", "simple_speaker_listener_v4"} <= set(names)
    assert len(names) == len(set(names))


def test_an_unknown_name_is_refused_with_the_list():
    with pytest.raises(ValueError, match=r"one of \['climbing', 'penalty', 'predator_prey', .*"
                                         r"'simple_spread_v4'"):
        make_pettingzoo_env("simple_spread_v9")
    with pytest.raises(TypeError, match="name must be a str"):
        make_pettingzoo_env(None)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="batched is only available for the matrix games"):
        make_pettingzoo_env("simple_spread_v4", batched=4)
    for batched in (True, 0, -1, 2.5, "4", [2, 0]):
        with pytest.raises(TypeError, match="batched must be a batch size"):
            make_pettingzoo_env("climbing", batched=batched)
    with pytest.raises(ValueError, match="k is the penalty game's parameter"):
        make_pettingzoo_env("climbing", k=-50)
    with pytest.raises(ValueError, match="k is the penalty game's parameter"):
        make_pettingzoo_env("climbing", batched=2, k=-50)
    with pytest.raises(ValueError, match="episode_length"):
        make_pettingzoo_env("penalty", episode_length=0)
