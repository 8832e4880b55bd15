"""DelayedChoiceEnv: specs, reward only at the end, decided by the first action alone."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import SerialEnv
from torchrl.envs.utils import check_env_specs

from torchrl_hrl.envs import DelayedChoiceEnv


@pytest.mark.parametrize("batch_size", [(), (5,), (2, 3)])
def test_specs(batch_size):
    check_env_specs(DelayedChoiceEnv(batch_size=batch_size, episode_length=4, action_dim=2))


def test_specs_in_a_serial_env():
    check_env_specs(SerialEnv(2, lambda: DelayedChoiceEnv(batch_size=[3], episode_length=4)))


def rollout(env, first_action, later_action, steps):
    """Actions: ``first_action(cue)`` at step 0, ``later_action`` random noise after."""
    def policy(td):
        obs = td["observation"]
        first = obs[..., 1:] == 0
        act = torch.where(first, first_action(obs[..., :1]), later_action(obs[..., :1]))
        return td.set("action", act)

    return env.rollout(steps, policy, break_when_any_done=False)


def test_reward_only_at_the_end_and_decided_by_the_first_action():
    env = DelayedChoiceEnv(batch_size=[64], episode_length=10)
    env.set_seed(1)
    noise = torch.Generator().manual_seed(2)
    later = lambda cue: torch.rand(cue.shape, generator=noise) * 2 - 1  # noqa: E731
    right = rollout(env, lambda cue: cue, later, 10)
    wrong = rollout(env, lambda cue: -cue, later, 10)
    hesitant = rollout(env, lambda cue: 0.4 * cue, later, 10)
    for td in (right, wrong):
        assert (td["next", "reward"][:, :-1] == 0).all()
        assert td["next", "done"][:, -1].all() and not td["next", "done"][:, :-1].any()
        assert td["next", "terminated"][:, -1].all() and not td["next", "truncated"].any()
        # the cue is shown at step 0 only
        assert (td["observation"][:, 1:, 0] == 0).all() and (td["observation"][:, 0, 0].abs() == 1).all()
    assert (right["next", "reward"][:, -1] == 1).all() and (wrong["next", "reward"][:, -1] == 0).all()
    torch.testing.assert_close(hesitant["next", "reward"][:, -1], torch.full((64, 1), 0.7))
    # the cue is random: both signs come up
    cues = right["cue"][:, 0, 0]
    assert (cues == 1).any() and (cues == -1).any()
    torch.testing.assert_close(right["next", "choice"][:, -1], right["cue"][:, -1])


def test_a_random_first_choice_scores_half_and_seeds_repeat():
    env = DelayedChoiceEnv(batch_size=[2000], episode_length=3, correct_reward=2.0,
                           wrong_reward=-1.0)
    env.set_seed(3)
    gen = torch.Generator().manual_seed(4)
    td = rollout(env, lambda cue: torch.rand(cue.shape, generator=gen) * 2 - 1,
                 lambda cue: torch.zeros_like(cue), 3)
    final = td["next", "reward"][:, -1, 0]
    assert final.min() >= -1.0 and final.max() <= 2.0
    assert abs(final.mean().item() - 0.5) < 0.05  # the mean of -1 and 2
    a0, cue = td["action"][:, 0, 0], td["cue"][:, 0, 0]
    torch.testing.assert_close(final, -1.0 + 3.0 * (1 + a0 * cue) / 2)
    env.set_seed(3)
    again = rollout(env, lambda cue: cue, lambda cue: cue, 3)
    assert (again["cue"] == td["cue"]).all()


def test_partial_reset_keeps_the_other_episodes():
    env = DelayedChoiceEnv(batch_size=[2], episode_length=5)
    td = env.reset()
    td["action"] = torch.ones(2, 1)
    td = env.step(td)["next"]
    td["_reset"] = torch.tensor([True, False]).unsqueeze(-1)
    out = env.reset(td)
    assert out["observation"][0, 1] == 0 and out["observation"][1, 1] == pytest.approx(0.2)
    assert out["choice"][1, 0] == 1 and out["choice"][0, 0] == 0

def test_the_cues_do_not_replay_the_global_rng():
    """Same seed for torch and the env: a uniform random first action still scores 0.5 on
    average (unmixed, the cue's coin and the action's draw would be the same numbers)."""
    torch.manual_seed(0)
    env = DelayedChoiceEnv(batch_size=[1000], episode_length=2)
    env.set_seed(0)
    td = env.rollout(2, break_when_any_done=False)
    assert abs(td["next", "reward"][:, -1].mean().item() - 0.5) < 0.05


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="episode_length must be >= 2"):
        DelayedChoiceEnv(episode_length=1)
    with pytest.raises(ValueError, match="action_dim must be a positive int"):
        DelayedChoiceEnv(action_dim=0)
