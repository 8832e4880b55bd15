"""DelayedReward: conservation of each episode's reward, release steps, truncation, partial resets, specs."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, RewardSum, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_hrl.transforms.delayed_reward import DelayedReward

torch.set_num_threads(1)


class VarLenEnv(EnvBase):
    """A batched env whose entries terminate after different, changing lengths (partial resets).

    Entry ``i``'s ``e``-th episode lasts ``lengths[i] + e % 3`` steps; rewards are random draws.
    """

    def __init__(self, lengths=(3, 7, 12), seed: int = 0):
        super().__init__(batch_size=[len(lengths)])
        bs = self.batch_size
        self.lengths = torch.tensor(lengths)
        self.observation_spec = Composite(observation=Unbounded(shape=(*bs, 1)), shape=bs)
        self.action_spec = Bounded(-1.0, 1.0, shape=(*bs, 1))
        self.reward_spec = Unbounded(shape=(*bs, 1))
        flag = Categorical(2, shape=(*bs, 1), dtype=torch.bool)
        self.full_done_spec = Composite(done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=bs)
        self._t = torch.zeros(bs, dtype=torch.long)
        self._episode = torch.zeros(bs, dtype=torch.long)
        self._gen = torch.Generator().manual_seed(seed)

    def _set_seed(self, seed):
        self._gen.manual_seed(int(seed or 0))

    def _obs(self, reward=None) -> TensorDictBase:
        term = (self._t >= self.lengths + self._episode % 3).unsqueeze(-1)
        out = TensorDict(observation=self._t.float().unsqueeze(-1), done=term.clone(), terminated=term,
                         truncated=torch.zeros_like(term), batch_size=self.batch_size)
        if reward is not None:
            out["reward"] = reward
        return out

    def _reset(self, tensordict=None, **kwargs):
        mask = None if tensordict is None else tensordict.get("_reset", None)
        mask = torch.ones(self.batch_size, dtype=torch.bool) if mask is None else mask.reshape(self.batch_size)
        self._episode = self._episode + (mask & (self._t > 0)).long()
        self._t = torch.where(mask, torch.zeros_like(self._t), self._t)
        return self._obs()

    def _step(self, tensordict):
        self._t = self._t + 1
        reward = torch.randn(*self.batch_size, 1, generator=self._gen)
        return self._obs(reward)


def expected_delayed(raw: torch.Tensor, done: torch.Tensor, k: int) -> torch.Tensor:
    """The delayed reward of one row, written out step by step."""
    out, acc, t = torch.zeros_like(raw), 0.0, 0
    for i in range(raw.shape[0]):
        acc, t = acc + raw[i].item(), t + 1
        if t % k == 0 or done[i]:
            out[i], acc = acc, 0.0
        if done[i]:
            t = 0
    return out


def check_rollout(td: TensorDictBase, k: int) -> None:
    td = td.reshape(-1, td.shape[-1])
    raw, delayed = td["next", "undelayed_reward"], td["next", "reward"]
    done = td["next", "done"].squeeze(-1)
    for row in range(td.shape[0]):
        exp = expected_delayed(raw[row, :, 0], done[row], k)
        torch.testing.assert_close(delayed[row, :, 0], exp, rtol=1e-5, atol=1e-5)
        # Conservation: each complete episode pays exactly what it earned.
        ends = (done[row].nonzero().squeeze(-1) + 1).tolist()
        for s, e in zip([0] + ends[:-1], ends, strict=True):
            torch.testing.assert_close(delayed[row, s:e].sum(), raw[row, s:e].sum(), rtol=1e-5, atol=1e-5)


def test_releases_every_k_and_at_episode_end_with_partial_resets():
    env = TransformedEnv(VarLenEnv(), DelayedReward(4, original_key="undelayed_reward"))
    env.set_seed(0)
    td = env.rollout(40, break_when_any_done=False)
    assert td["next", "done"].any(1).all()  # every entry finished episodes, at different times
    check_rollout(td, 4)
    # Entry 2's first episode lasts 12 steps: released at 4, 8 and 12 (its end), zero elsewhere.
    nonzero = (td["next", "reward"][2, :12, 0] != 0).nonzero().squeeze(-1).tolist()
    assert nonzero == [3, 7, 11]


def test_default_delay_is_twenty():
    t = DelayedReward()
    assert t.delay == 20


@settings(max_examples=12)
@given(k=st.integers(1, 9), lengths=st.lists(st.integers(1, 15), min_size=1, max_size=4),
       max_steps=st.one_of(st.none(), st.integers(1, 10)), seed=st.integers(0, 100))
def test_conservation_property(k, lengths, max_steps, seed):
    """Whatever the delay, episode lengths and time limit, each episode's total is kept."""
    transforms = [DelayedReward(k, original_key="undelayed_reward")]
    if max_steps is not None:  # a time limit before the delay: it truncates episodes
        transforms.insert(0, StepCounter(max_steps=max_steps))
    env = TransformedEnv(VarLenEnv(tuple(lengths), seed=seed), Compose(*transforms))
    env.set_seed(seed)
    td = env.rollout(30, break_when_any_done=False)
    check_rollout(td, k)


def test_truncation_releases_the_sum():
    env = TransformedEnv(VarLenEnv((50,)), Compose(StepCounter(max_steps=6),
                                                    DelayedReward(4, original_key="undelayed_reward")))
    td = env.rollout(12, break_when_any_done=False)
    assert td["next", "truncated"][0, 5].item() and td["next", "truncated"][0, 11].item()
    nonzero = (td["next", "reward"][0, :, 0] != 0).nonzero().squeeze(-1).tolist()
    assert nonzero == [3, 5, 9, 11]  # step 4, truncation at 6, then 4 and 6 of the next episode
    check_rollout(td, 4)


def test_partial_reset_keeps_the_other_entries_state():
    env = TransformedEnv(VarLenEnv((30, 30)), DelayedReward(10))
    td = env.reset()
    for _ in range(3):
        td["action"] = torch.zeros(2, 1)
        td = env.step(td)["next"]
    acc = td["delayed_reward_sum"].clone()
    td["_reset"] = torch.tensor([[True], [False]])
    td = env.reset(td)
    assert td["delayed_reward_sum"][0].item() == 0.0 and td["delayed_reward_step"][0].item() == 0
    assert td["delayed_reward_sum"][1].item() == acc[1].item() and td["delayed_reward_step"][1].item() == 3


def test_specs_single_serial_and_composed():
    check_env_specs(TransformedEnv(VarLenEnv(), DelayedReward(3)))
    check_env_specs(TransformedEnv(VarLenEnv(), Compose(StepCounter(5), DelayedReward(3), RewardSum())))
    serial = SerialEnv(2, lambda: TransformedEnv(VarLenEnv((2, 5)), DelayedReward(3)))
    check_env_specs(serial)
    outside = TransformedEnv(SerialEnv(2, lambda: VarLenEnv((2, 5))), DelayedReward(3, original_key="raw"))
    check_env_specs(outside)
    td = outside.rollout(20, break_when_any_done=False)
    assert td["next", "reward"].shape == td["next", "raw"].shape == (2, 2, 20, 1)


def test_episode_reward_sum_matches_at_episode_end():
    env = TransformedEnv(VarLenEnv(), Compose(DelayedReward(5, original_key="raw"), RewardSum()))
    td = env.rollout(30, break_when_any_done=False)
    done = td["next", "done"]
    first_end = done[0, :, 0].nonzero()[0].item()
    torch.testing.assert_close(td["next", "episode_reward"][0, first_end], td["next", "raw"][0, :first_end + 1].sum(0))


def test_bad_arguments_fail_clearly():
    with pytest.raises(ValueError, match="delay"):
        DelayedReward(0)
    with pytest.raises(ValueError, match="must differ"):
        DelayedReward(3, accumulator_key="reward")
    with pytest.raises(ValueError, match="reward_key"):
        _ = TransformedEnv(VarLenEnv(), DelayedReward(3, reward_key="nope")).observation_spec
    with pytest.raises(NotImplementedError, match="env transform"):
        DelayedReward(3)(TensorDict(batch_size=[]))


@pytest.mark.slow
def test_parallel_env_specs():
    from torchrl.envs import ParallelEnv

    env = TransformedEnv(ParallelEnv(2, VarLenEnv, mp_start_method="fork"), DelayedReward(3, original_key="raw"))
    try:
        check_env_specs(env)
        check_rollout(env.rollout(15, break_when_any_done=False).rename_key_(("next", "raw"),
                                                                             ("next", "undelayed_reward")), 3)
    finally:
        env.close()
