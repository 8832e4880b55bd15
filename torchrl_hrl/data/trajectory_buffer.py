"""GASIL's good-trajectory buffer: the K best episodes by return, sampled as (observation, action) pairs.

Guo, Oh, Singh, Lee, "Generative Adversarial Self-Imitation Learning" (2018),
https://arxiv.org/abs/1812.00950, Algorithm 1 ("update good trajectory buffer B using tau_pi").
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyTensorStorage, TensorDictMaxValueWriter, TensorDictReplayBuffer

from torchrl_hrl._checks import check_key, check_positive_int

__all__ = ["TopKTrajectoryBuffer"]


class TopKTrajectoryBuffer:
    """Keeps the ``capacity`` best complete episodes by return; samples pairs from them.

    Built on TorchRL: a :class:`~torchrl.data.LazyTensorStorage` of ``capacity`` episodes, each
    padded to ``max_episode_length`` steps with a validity ``mask``, written through a
    :class:`~torchrl.data.TensorDictMaxValueWriter` ranked by the episode return, so that an
    episode enters only if it beats the worst one kept (ties keep the older one), and, with
    ``min_return``, only if its return exceeds that.

    :meth:`extend` takes collector output, ``[T]`` or ``[N, T]`` (time last), cuts it into
    episodes at ``("next", done_key)`` and keeps the unfinished tail of each of the ``N`` rows until
    a later call completes it, so episodes cut by a collector batch are not lost.

    The return that ranks an episode is the sum over its steps of ``("next", reward_key)``
    (with :class:`~torchrl_hrl.transforms.delayed_reward.DelayedReward` that sum equals the
    undelayed one). It must be one number per step: a team reward at the root (``"reward"``,
    ``[T, 1]``), or, for per-agent data, one agent's reward under its group
    (``reward_key=(group, "reward")`` of shape ``[T, n_agents, 1]`` with ``agent_index=i``). A
    reward with several entries per step and no ``agent_index`` is refused rather than summed
    over the agents. A per-agent entry without the trailing unit dim (``[T, n_agents]``, as
    PettingZoo infos come) is taken too.

    With ``return_decay = gamma < 1``, :meth:`decay_returns` lowers every stored return by
    ``(1 - gamma) |R|`` (``gamma R`` for positive returns, so the decay works whatever the sign),
    so that old episodes can be displaced by newer, slightly worse ones. :meth:`update` is one
    iteration's buffer update (GASIL's Algorithm 1): :meth:`extend`, then :meth:`decay_returns`.

    Args:
        capacity (int): ``K``, the number of episodes kept.
        max_episode_length (int): the longest episode that can be stored.

    Keyword Args:
        keys (sequence of NestedKey, optional): the per-step entries kept and returned by
            :meth:`sample`. Defaults to ``("observation", "action")``.
        reward_key (NestedKey, optional): under ``"next"``. Defaults to ``"reward"``.
        agent_index (int, optional): with a per-agent ``reward_key`` (``[T, n_agents, 1]``),
            the agent whose return ranks the episodes. Defaults to ``None`` (one reward per step).
        done_key (NestedKey, optional): under ``"next"``. Defaults to ``"done"``.
        return_decay (float, optional): ``gamma`` in ``(0, 1]``. Defaults to ``1.0`` (no decay).
        subtrajectory_length (int, optional): cut each complete episode into consecutive pieces of
            at most this many steps (the last piece may be shorter) that compete for a place
            each, ranked by their own partial return: IGASIL's sub-trajectory buffer, which keeps
            the good parts of episodes whose total is poor. Defaults to ``None`` (whole episodes).
        min_return (float, optional): episodes whose return is not above it are never kept,
            for a sparse reward whose episodes mostly earn nothing: the buffer then holds only
            episodes that earned something, rather than the first ``capacity`` that earned 0
            (which would tie with every later 0 and stay). Defaults to ``None`` (any return).
        generator (torch.Generator, optional): for :meth:`sample`; the global RNG by default.
        device (torch.device, optional): where the kept episodes are stored. Defaults to the CPU.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> buf = TopKTrajectoryBuffer(2, max_episode_length=4)
        >>> done = torch.tensor([0, 1, 0, 0, 1, 1, 0], dtype=torch.bool).unsqueeze(-1)
        >>> frames = TensorDict(observation=torch.arange(7.0).unsqueeze(-1), action=torch.zeros(7, 1),
        ...     next=TensorDict(reward=torch.tensor([1.0, 1, 5, 5, 5, 0, 9]).unsqueeze(-1), done=done,
        ...                     batch_size=[7]), batch_size=[7])
        >>> buf.extend(frames)  # episodes: steps 0-1 (return 2), 2-4 (15), 5 (0); step 6 is unfinished
        >>> buf.returns()
        [15.0, 2.0]
        >>> sorted(buf.sample(100)["observation"].unique().tolist())  # pairs from the two kept episodes
        [0.0, 1.0, 2.0, 3.0, 4.0]

        Per-agent data, ranked by agent 1's return:

        >>> reward = torch.tensor([[1.0, 0], [0, 2], [5, 0], [0, 1]]).unsqueeze(-1)  # [T, 2, 1]
        >>> done = torch.tensor([False, True, False, True]).unsqueeze(-1)
        >>> frames = TensorDict({("agents", "observation"): torch.zeros(4, 2, 3),
        ...     ("next", "agents", "reward"): reward, ("next", "done"): done}, batch_size=[4])
        >>> buf = TopKTrajectoryBuffer(1, 4, keys=[("agents", "observation")],
        ...                            reward_key=("agents", "reward"), agent_index=1)
        >>> buf.extend(frames)  # agent 1 earned 2 in the first episode, 1 in the second
        >>> buf.returns()
        [2.0]
    """

    def __init__(
        self,
        capacity: int,
        max_episode_length: int,
        *,
        keys: Sequence[NestedKey] = ("observation", "action"),
        reward_key: NestedKey = "reward",
        agent_index: int | None = None,
        done_key: NestedKey = "done",
        return_decay: float = 1.0,
        subtrajectory_length: int | None = None,
        min_return: float | None = None,
        generator: torch.Generator | None = None,
        device: torch.device | str | None = None,
    ):
        self.capacity = check_positive_int(capacity, "capacity")
        self.max_episode_length = check_positive_int(max_episode_length, "max_episode_length")
        if isinstance(keys, str):
            keys = [keys]
        self.keys = [check_key(k, "keys") for k in keys]
        if not self.keys:
            raise ValueError("keys must name at least one per-step entry")
        self.reward_key = ("next", *_as_tuple(check_key(reward_key, "reward_key")))
        if agent_index is not None and (
            isinstance(agent_index, bool) or not isinstance(agent_index, int) or agent_index < 0
        ):
            raise ValueError(f"agent_index must be None or an int >= 0, got {agent_index!r}")
        self.agent_index = agent_index
        self.done_key = ("next", *_as_tuple(check_key(done_key, "done_key")))
        if isinstance(return_decay, bool) or not isinstance(return_decay, (int, float)) or not (
            math.isfinite(return_decay) and 0.0 < return_decay <= 1.0
        ):
            raise ValueError(f"return_decay must be in (0, 1], got {return_decay!r}")
        self.return_decay = float(return_decay)
        if subtrajectory_length is not None:
            check_positive_int(subtrajectory_length, "subtrajectory_length")
        self.subtrajectory_length = subtrajectory_length
        if min_return is not None and (isinstance(min_return, bool) or not isinstance(
                min_return, (int, float)) or not math.isfinite(min_return)):
            raise ValueError(f"min_return must be a finite number or None, got {min_return!r}")
        self.min_return = min_return
        self.generator = generator
        self.device = torch.device("cpu") if device is None else torch.device(device)
        self._rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(self.capacity, device=self.device),
            writer=TensorDictMaxValueWriter(rank_key="episode_return"),
        )
        self._pending: dict[int, TensorDictBase] = {}
        self.episodes_seen = 0

    # ---------------------------------------------------------------- writing
    def extend(self, frames: TensorDictBase) -> None:
        """Add collector frames ``[T]`` or ``[N, T]``; complete episodes compete for a place."""
        if frames.batch_dims == 1:
            frames = frames.unsqueeze(0)
        if frames.batch_dims != 2:
            raise ValueError(f"frames must be [T] or [N, T] (time last), got batch_size {tuple(frames.batch_size)}")
        missing = [k for k in [*self.keys, self.reward_key, self.done_key] if k not in frames.keys(True)]
        if missing:
            raise KeyError(f"TopKTrajectoryBuffer.extend: frames lack {missing}")
        data = frames.select(*self.keys, self.reward_key, self.done_key)
        episodes = []
        for row in range(data.shape[0]):  # rows are envs: their pending tails differ in length
            seq = data[row]
            if row in self._pending:
                seq = torch.cat([self._pending.pop(row), seq], 0)
            done = seq.get(self.done_key).reshape(seq.shape[0], -1).any(-1)
            ends = (done.nonzero().squeeze(-1) + 1).tolist()
            starts = [0] + ends[:-1] if ends else []
            for s, e in zip(starts, ends, strict=True):
                piece = self.subtrajectory_length or e - s
                episodes.extend(seq[i:min(i + piece, e)] for i in range(s, e, piece))
            tail = ends[-1] if ends else 0
            if tail < seq.shape[0]:
                self._pending[row] = seq[tail:].clone()
        if episodes:
            self._add(episodes)

    def _add(self, episodes: list[TensorDictBase]) -> None:
        L = self.max_episode_length
        too_long = [ep.shape[0] for ep in episodes if ep.shape[0] > L]
        if too_long:
            raise ValueError(f"an episode of {max(too_long)} steps exceeds max_episode_length={L}")
        padded = []
        for ep in episodes:
            n = ep.shape[0]
            ret = self._episode_return(ep.get(self.reward_key))
            steps = ep.select(*self.keys)
            pad = steps[:1].expand(L - n).clone().zero_() if n < L else None
            steps = torch.cat([steps, pad], 0) if pad is not None else steps
            mask = torch.arange(L, device=steps.device) < n
            padded.append(TensorDict(steps=steps, mask=mask, episode_return=ret.float(),
                                     length=torch.tensor(n), batch_size=[]))
        self.episodes_seen += len(padded)
        if self.min_return is not None:
            padded = [ep for ep in padded if ep.get("episode_return").item() > self.min_return]
        if padded:
            self._rb.extend(torch.stack(padded))

    def _episode_return(self, reward: torch.Tensor) -> torch.Tensor:
        """The sum over the steps of one reward per step (one agent's, with ``agent_index``)."""
        if self.agent_index is not None:
            if reward.ndim == 2:  # [T, n_agents]: a per-agent info without the unit dim
                reward = reward.unsqueeze(-1)
            if reward.ndim < 3 or not self.agent_index < reward.shape[-2]:
                raise ValueError(
                    f"agent_index={self.agent_index} needs a per-agent reward "
                    f"{self.reward_key[1:]!r} of shape [T, n_agents(, 1)] with more than "
                    f"{self.agent_index} agents, got {tuple(reward.shape)}"
                )
            reward = reward[..., self.agent_index, :]
        per_step = reward.reshape(reward.shape[0], -1)
        if per_step.shape[1] != 1:
            raise ValueError(
                f"the reward {self.reward_key[1:]!r} has {per_step.shape[1]} entries per step "
                f"(shape {tuple(reward.shape)}): rank by a team reward at the root, or pass "
                f"agent_index to rank by one agent's return"
            )
        return per_step.sum().reshape(())

    def update(self, frames: TensorDictBase) -> None:
        """One iteration's update of the buffer: :meth:`extend`, then :meth:`decay_returns`."""
        self.extend(frames)
        self.decay_returns()

    def clear_pending(self) -> None:
        """Drop the unfinished episode tails (e.g. when the envs restart, as after a resume)."""
        self._pending.clear()

    def decay_returns(self, times: int = 1) -> None:
        """``R <- R - (1 - return_decay) |R|``, ``times`` over, for every stored episode.

        A no-op when ``return_decay == 1`` or ``times == 0``.
        """
        if isinstance(times, bool) or not isinstance(times, int) or times < 0:
            raise ValueError(f"times must be an int >= 0, got {times!r}")
        if self.return_decay == 1.0 or len(self) == 0 or times == 0:
            return
        episodes = self.episodes()
        ret = episodes.get("episode_return")
        # (1 - d)^n for positive returns, (1 + d)^n for negative ones: n single decays at once.
        d = 1.0 - self.return_decay
        factor = torch.where(ret >= 0, torch.full_like(ret, 1.0 - d), torch.full_like(ret, 1.0 + d))
        episodes.set("episode_return", ret * factor**times)
        # The writer ranks by the returns it saw when the episodes were written: write them
        # again, in storage order, so that each keeps its slot and is ranked by its new return.
        self._rb.empty()
        self._rb.extend(episodes)

    # ---------------------------------------------------------------- reading
    def __len__(self) -> int:
        return len(self._rb)

    def returns(self) -> list[float]:
        """The stored returns, best first."""
        if len(self) == 0:
            return []
        return sorted(self.episodes().get("episode_return").tolist(), reverse=True)

    def episodes(self) -> TensorDictBase:
        """The stored episodes ``[n, max_episode_length]`` (entries ``steps``, ``mask``, ``episode_return``)."""
        if len(self) == 0:
            raise RuntimeError("the buffer is empty")
        return self._rb.storage[torch.arange(len(self))]

    def num_steps(self) -> int:
        return int(self.episodes().get("length").sum()) if len(self) else 0

    def sample(self, batch_size: int) -> TensorDictBase:
        """``batch_size`` steps drawn uniformly (with replacement) from the valid steps of the kept episodes."""
        check_positive_int(batch_size, "batch_size")
        eps = self.episodes()
        flat_mask = eps.get("mask").reshape(-1)
        valid = flat_mask.nonzero().squeeze(-1)
        pick = valid[torch.randint(len(valid), (batch_size,), generator=self.generator)]
        return eps.get("steps").reshape(-1)[pick]

    def state_dict(self) -> dict:
        """The kept episodes, ranks and pending tails, for checkpoints (tensors only)."""
        state = {"episodes_seen": torch.tensor(self.episodes_seen)}
        if len(self):
            state["episodes"] = _td_state(self.episodes())
        state["pending"] = {str(k): _td_state(v) for k, v in self._pending.items()}
        return state

    def load_state_dict(self, state: dict) -> None:
        self._rb.empty()
        self._pending = {int(k): _td_load(v) for k, v in state["pending"].items()}
        if "episodes" in state:
            eps = _td_load(state["episodes"])
            eps.get("steps").batch_size = eps.get("mask").shape  # [n, max_episode_length]
            self._rb.extend(eps.to(self.device))
        self.episodes_seen = int(state["episodes_seen"])

    def __repr__(self) -> str:
        return f"{type(self).__name__}(capacity={self.capacity}, stored={len(self)}, keys={self.keys})"


def _td_state(td: TensorDictBase) -> dict:
    return {"data": td.to("cpu").to_dict(), "batch_size": torch.tensor(list(td.batch_size))}


def _td_load(state: dict) -> TensorDictBase:
    return TensorDict.from_dict(state["data"], batch_size=state["batch_size"].tolist())


def _as_tuple(key: NestedKey) -> tuple:
    return key if isinstance(key, tuple) else (key,)
