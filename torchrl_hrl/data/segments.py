"""High-level (HIRO) transitions built from the low-level frames a collector produces."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey, unravel_key

from torchrl_hrl._checks import check_key, check_positive_int

__all__ = ["SegmentBuilder"]


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def _check_keys(keys, name: str) -> list[NestedKey]:
    if isinstance(keys, str):
        # A bare key is a common slip; a tuple is read as a list of keys, never as one nested key.
        keys = [keys]
    if not isinstance(keys, Sequence):
        raise TypeError(f"{name} must be a sequence of NestedKeys, got {keys!r}")
    out = [check_key(k, f"{name}[{i}]") for i, k in enumerate(keys)]
    if not out:
        raise ValueError(f"{name} must hold at least one key")
    if len(set(out)) != len(out):
        raise ValueError(f"{name} must not repeat a key, got {out}")
    return out


class SegmentBuilder:
    """Cuts a stream of low-level frames into HIRO's high-level transitions.

    In HIRO the high level acts every ``c`` environment steps: it picks a goal ``g_t`` at ``s_t``, the low
    level follows it for ``c`` steps, and the high level's transition is
    ``(s_t, g_t, sum_{i<c} R_{t+i}, s_{t+c})`` together with the ``c`` low-level states and actions that the
    off-policy goal correction needs to relabel ``g_t`` later
    (`Nachum et al. 2018, "Data-Efficient Hierarchical Reinforcement Learning" <https://arxiv.org/abs/1805.08296>`_).

    A *segment* is a maximal run of consecutive frames of one env that starts at a frame whose
    ``refresh_key`` flag is True (the high level chose a fresh goal there) and ends at the frame before the
    next refresh or at a frame whose ``("next", done_key)`` is True, whichever comes first. It has ``c``
    frames, fewer when the episode ends inside it.

    The builder is stateful: a segment that a collector batch cuts (the last frames of an env in the batch,
    fewer than ``c`` and not done) is carried over and completed by the next call, so the result does not
    depend on where the frames were cut into batches. Each call returns only the segments it completed,
    ordered by (env, time). Frames of an env stream seen before its first refresh (after construction or
    :meth:`reset`, when the collector is mid-segment) cannot be attributed to a goal start and are dropped.

    Everything is computed with batched tensor ops (flatten env-major, prepend the carry with a stable
    sort, segment ids from a cumulative sum of start flags, scatter into padded ``[N, c, ...]``); there is
    no Python loop over envs, segments or steps.

    Args:
        c (int): the high-level period, i.e. the longest segment. Must equal the period of the module
            that refreshes the goal; a segment longer than ``c`` raises a ``ValueError``.

    Keyword Args:
        hi_keys (sequence of NestedKey, optional): the high level's inputs. Each is read at the segment's
            first frame (``s_t``) and, under ``"next"``, at its last frame (``s_{t+c}``).
            Defaults to ``("observation",)``.
        goal_key (NestedKey, optional): the goal the low level followed; read at the segment's first frame,
            it is the high level's action. Defaults to ``"goal"``.
        action_key (NestedKey, optional): the low-level action. Only used to build the default
            ``segment_keys``. Defaults to ``"action"``.
        refresh_key (NestedKey, optional): boolean ``[..., 1]`` flag, True where a fresh goal was chosen.
            Defaults to ``"goal_refreshed"`` beside ``goal_key`` (where ``GoalRefresh`` writes it).
        reward_key (NestedKey, optional): full key of the env reward, summed over the segment and written
            at the same key. Defaults to ``("next", "reward")``.
        done_key (NestedKey, optional): read and written under ``"next"``. Defaults to ``"done"``.
        terminated_key (NestedKey, optional): read and written under ``"next"``. Defaults to
            ``"terminated"``.
        truncated_key (NestedKey, optional): read and written under ``"next"``; when the frames lack it,
            it is computed as ``done & ~terminated``. Defaults to ``"truncated"``.
        segment_keys (sequence of NestedKey, optional): per-step keys copied, zero-padded, into
            ``(segment_prefix, key)`` with shape ``[N, c, *feature_shape]``. Defaults to
            ``(hi_keys[0], action_key)``, i.e. ``("observation", "action")``.
        segment_prefix (str, optional): namespace of the per-step outputs. Defaults to ``"segment"``.
        mask_key (NestedKey, optional): written at ``(segment_prefix, mask_key)``: ``[N, c]`` bool, True
            for real steps. Defaults to ``"mask"``.
        length_key (NestedKey, optional): written at ``(segment_prefix, length_key)``: ``[N]`` int64
            number of real steps. Defaults to ``"length"``.
        reward_scale (float, optional): multiplies the summed reward (HIRO uses 0.1). Defaults to ``1.0``.

    Per-agent data: when the refresh flag lives in a group whose batch is ``[*E, T, *A]`` (TorchRL's
    multi-agent layout, e.g. ``("agents", "goal_refreshed")`` with ``A = (n_agents,)``), every
    (env, agent) pair is a stream of its own. Entries of that group are read per agent; entries
    outside it (the shared ``("next", "done")``, a team reward) are shared by the env's agents.
    Each output row is then one agent's segment (keys keep their names, the group's batch becomes
    ``[N]``), and ``(segment_prefix, "agent")`` ``[N]`` int64 holds the agent's flat index in ``A``.

    Input: a TensorDict with batch shape ``[*E, T]`` (time last, any number of env dims, possibly none)
    holding the keys above. Output: a TensorDict with batch shape ``[N]`` holding ``hi_keys``,
    ``goal_key``, ``("next", k)`` for ``k`` in ``hi_keys``, ``reward_key``, ``("next", done_key)``,
    ``("next", terminated_key)``, ``("next", truncated_key)`` and the ``segment_prefix`` entries.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> # one env, c=2, six frames; the episode ends at frame 2, inside the second segment
        >>> obs = torch.arange(6.0).unsqueeze(-1)
        >>> done = torch.tensor([0, 0, 1, 0, 0, 0], dtype=torch.bool).unsqueeze(-1)
        >>> frames = TensorDict(
        ...     {
        ...         "observation": obs,
        ...         "goal": obs + 100,
        ...         "action": -obs,
        ...         "goal_refreshed": torch.tensor([1, 0, 1, 1, 0, 1], dtype=torch.bool).unsqueeze(-1),
        ...         ("next", "observation"): obs + 1,
        ...         ("next", "reward"): torch.ones(6, 1),
        ...         ("next", "done"): done,
        ...         ("next", "terminated"): done,
        ...     },
        ...     batch_size=[6],
        ... )
        >>> builder = SegmentBuilder(2)
        >>> segments = builder(frames)
        >>> segments.batch_size
        torch.Size([3])
        >>> segments["observation"].squeeze(-1)
        tensor([0., 2., 3.])
        >>> segments["next", "observation"].squeeze(-1)
        tensor([2., 3., 5.])
        >>> segments["next", "reward"].squeeze(-1)
        tensor([2., 1., 2.])
        >>> segments["next", "done"].squeeze(-1)
        tensor([False,  True, False])
        >>> segments["segment", "length"]
        tensor([2, 1, 2])
        >>> segments["segment", "action"].squeeze(-1)
        tensor([[-0., -1.],
                [-2.,  0.],
                [-3., -4.]])
        >>> # frame 5 starts a segment the next batch will complete: it is carried over
        >>> builder.state_dict()["carry"]["observation"].squeeze(-1)
        tensor([5.])
    """

    def __init__(
        self,
        c: int,
        *,
        hi_keys: Sequence[NestedKey] = ("observation",),
        goal_key: NestedKey = "goal",
        action_key: NestedKey = "action",
        refresh_key: NestedKey | None = None,
        reward_key: NestedKey = ("next", "reward"),
        done_key: NestedKey = "done",
        terminated_key: NestedKey = "terminated",
        truncated_key: NestedKey = "truncated",
        segment_keys: Sequence[NestedKey] | None = None,
        segment_prefix: str = "segment",
        mask_key: NestedKey = "mask",
        length_key: NestedKey = "length",
        reward_scale: float = 1.0,
    ) -> None:
        self.c = check_positive_int(c, "c")
        self.hi_keys = _check_keys(hi_keys, "hi_keys")
        self.goal_key = check_key(goal_key, "goal_key")
        self.action_key = check_key(action_key, "action_key")
        if refresh_key is None:
            # Beside the goal, as GoalRefresh writes it: per-agent goals have per-agent flags.
            refresh_key = unravel_key((*_as_tuple(self.goal_key)[:-1], "goal_refreshed"))
        self.refresh_key = check_key(refresh_key, "refresh_key")
        self.reward_key = check_key(reward_key, "reward_key")
        self.done_key = unravel_key(("next", check_key(done_key, "done_key")))
        self.terminated_key = unravel_key(("next", check_key(terminated_key, "terminated_key")))
        self.truncated_key = unravel_key(("next", check_key(truncated_key, "truncated_key")))
        if segment_keys is None:
            segment_keys = (self.hi_keys[0], self.action_key)
        self.segment_keys = _check_keys(segment_keys, "segment_keys")
        if not isinstance(segment_prefix, str) or not segment_prefix:
            raise TypeError(f"segment_prefix must be a non-empty str, got {segment_prefix!r}")
        self.segment_prefix = segment_prefix
        self.mask_key = unravel_key((segment_prefix, check_key(mask_key, "mask_key")))
        self.length_key = unravel_key((segment_prefix, check_key(length_key, "length_key")))
        self.agent_key = unravel_key((segment_prefix, "agent"))
        if isinstance(reward_scale, bool) or not isinstance(reward_scale, (int, float)):
            raise TypeError(f"reward_scale must be a float, got {reward_scale!r}")
        if not math.isfinite(reward_scale):
            raise ValueError(f"reward_scale must be finite, got {reward_scale!r}")
        self.reward_scale = float(reward_scale)

        self.next_hi_keys = [unravel_key(("next", k)) for k in self.hi_keys]
        # Keys read from the frames (dict keeps order and removes duplicates).
        self._required = list(
            dict.fromkeys(
                [
                    *self.hi_keys,
                    self.goal_key,
                    *self.next_hi_keys,
                    self.refresh_key,
                    self.reward_key,
                    self.done_key,
                    self.terminated_key,
                    *self.segment_keys,
                ]
            )
        )
        # The truncated flag is always materialised in the working frames (and the carry), so a carry made
        # from frames without it concatenates with frames that have it.
        self._work_keys = list(dict.fromkeys([*self._required, self.truncated_key]))
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Drop the carried frames and forget where each env's stream stands."""
        self._env_shape: torch.Size | None = None
        # Frames of unfinished segments, env-major, with their flat env index.
        self._carry: dict[NestedKey, torch.Tensor] | None = None
        self._carry_env: torch.Tensor | None = None
        # Per env: True when its last frame closed a segment, so its next frame must be a refresh.
        self._expect_refresh: torch.Tensor | None = None

    def state_dict(self) -> dict:
        """The carry and per-env stream state, made of plain containers and tensors.

        The carried frames are stored as a nested dict of tensors (``TensorDict.to_dict()``) rather than a
        TensorDict, so a checkpoint holding them loads with ``torch.load(..., weights_only=True)``.
        """
        carry = None
        if self._carry is not None:
            carry = self._carry_td().to_dict()
        return {
            "c": self.c,
            "env_shape": None if self._env_shape is None else list(self._env_shape),
            "carry": carry,
            "carry_env": None if self._carry_env is None else self._carry_env.clone(),
            "expect_refresh": None
            if self._expect_refresh is None
            else self._expect_refresh.clone(),
        }

    def load_state_dict(self, state_dict: dict) -> None:
        """Restore what :meth:`state_dict` returned (``carry`` may be a dict or a TensorDict)."""
        missing = {"c", "env_shape", "carry", "carry_env", "expect_refresh"} - set(state_dict)
        if missing:
            raise KeyError(f"SegmentBuilder state_dict lacks {sorted(missing)}")
        if state_dict["c"] != self.c:
            raise ValueError(
                f"state_dict was saved with c={state_dict['c']}, this builder has c={self.c}"
            )
        self.reset()
        if state_dict["env_shape"] is not None:
            self._env_shape = torch.Size(state_dict["env_shape"])
        if state_dict["expect_refresh"] is not None:
            self._expect_refresh = state_dict["expect_refresh"].clone().bool()
        carry = state_dict["carry"]
        if carry is not None:
            env = state_dict["carry_env"]
            if env is None:
                raise ValueError("state_dict has a carry but no carry_env")
            if not isinstance(carry, TensorDictBase):
                carry = TensorDict.from_dict(carry, batch_size=[env.shape[0]])
            missing_keys = [k for k in self._work_keys if k not in carry.keys(include_nested=True)]
            if missing_keys:
                raise KeyError(f"the carry in state_dict lacks {missing_keys}")
            self._carry = {k: carry.get(k).clone() for k in self._work_keys}
            self._carry_env = env.clone().long()

    def _carry_td(self) -> TensorDict:
        td = TensorDict(batch_size=[self._carry_env.shape[0]])
        for k, v in self._carry.items():
            td.set(k, v)
        return td

    # ------------------------------------------------------------------ main
    def __call__(self, frames: TensorDictBase) -> TensorDict:
        """Consume frames ``[*E, T]`` and return the segments completed by them, batch ``[N]``."""
        if not isinstance(frames, TensorDictBase):
            raise TypeError(f"SegmentBuilder expects a TensorDict, got {type(frames).__name__}")
        if frames.batch_dims < 1:
            raise ValueError(
                "frames must have at least one batch dim (time, last), got batch_size "
                f"{tuple(frames.batch_size)}"
            )
        present = frames.keys(include_nested=True)
        missing = [k for k in self._required if k not in present]
        if missing:
            leaves = sorted(map(str, frames.keys(include_nested=True, leaves_only=True)))
            raise KeyError(f"SegmentBuilder: frames lack the keys {missing}; they hold {leaves}")

        # Per-agent refresh flags (in a group of batch [*E, T, *A]) make every (env, agent) pair a
        # stream of its own; entries outside the group (shared done, team reward) are broadcast.
        agent_shape = self._agent_shape(frames)
        env_shape = frames.batch_size[:-1] + agent_shape
        n_time = frames.batch_size[-1]
        n_env = math.prod(env_shape)
        c = self.c

        # Stream state of this call; committed to self only once every check has passed.
        carry, carry_env, expect_refresh = self._carry, self._carry_env, self._expect_refresh
        if self._env_shape is not None and env_shape != self._env_shape:
            if carry is not None:
                raise ValueError(
                    f"the env batch shape changed from {tuple(self._env_shape)} to {tuple(env_shape)} while "
                    "frames of unfinished segments are carried over; call reset() first"
                )
            expect_refresh = None
        if expect_refresh is None:
            expect_refresh = torch.zeros(n_env, dtype=torch.bool)

        # Flatten stream-major: with time the last frame dim, frame (e, t) lands at e * T + t.
        work: dict[NestedKey, torch.Tensor] = {}
        for k in self._required:
            work[k] = self._streams(frames, k, agent_shape)
        if self.truncated_key in present:
            work[self.truncated_key] = self._streams(frames, self.truncated_key, agent_shape)
        else:
            done = work[self.done_key]
            work[self.truncated_key] = done.bool() & ~work[self.terminated_key].bool().reshape(
                done.shape
            )
        device = work[self.refresh_key].device
        env = torch.arange(n_env, device=device).repeat_interleave(n_time)

        if carry is not None:
            # Carry first, then the new frames; a stable sort by env id keeps each env's frames in time
            # order (carry frames precede the new ones) and puts envs one after another.
            for k in self._work_keys:
                try:
                    work[k] = torch.cat([carry[k].to(device), work[k]], 0)
                except RuntimeError as err:
                    raise ValueError(
                        f"key {k!r}: the carried frames have shape {tuple(carry[k].shape[1:])} per frame, "
                        f"the new frames {tuple(work[k].shape[1:])}"
                    ) from err
            env = torch.cat([carry_env.to(device), env])
            order = torch.argsort(env, stable=True)
            env = env[order]
            work = {k: v[order] for k, v in work.items()}

        n_frames = env.shape[0]
        refresh = self._flag(work[self.refresh_key], n_frames, self.refresh_key)
        done = self._flag(work[self.done_key], n_frames, self.done_key)
        expect_refresh = expect_refresh.to(device)

        env_first = torch.ones(n_frames, dtype=torch.bool, device=device)
        env_first[1:] = env[1:] != env[:-1]
        env_last = torch.ones(n_frames, dtype=torch.bool, device=device)
        env_last[:-1] = env_first[1:]
        prev_done = torch.zeros(n_frames, dtype=torch.bool, device=device)
        prev_done[1:] = done[:-1] & ~env_first[1:]

        # A reset must refresh the goal: a frame after an episode end (in this call, or at the end of the
        # previous call) that keeps the old goal is a pipeline error, not a segment boundary to guess.
        after_end = (prev_done | (env_first & expect_refresh[env])) & ~refresh
        self._fail_at(
            after_end, env, env_shape,
            lambda i: f"a frame that follows the end of an episode or of a complete {c}-step segment "
            f"has {self.refresh_key!r} False; the goal must be refreshed there (the GoalRefresh period "
            f"must equal c={c} and it must refresh at every reset)",
        )

        # Segment boundaries: every refresh, plus the first frame of each env stream (so a stream that
        # begins mid-segment forms an "orphan" segment, treated like the others but never emitted).
        start = refresh | env_first
        seg_first = start.nonzero().squeeze(-1)
        n_seg = seg_first.shape[0]
        seg_id = torch.cumsum(start.long(), 0) - 1
        seg_last = torch.cat([seg_first[1:], seg_first.new_tensor([n_frames])])[:n_seg] - 1
        length = seg_last - seg_first + 1
        valid = refresh[seg_first]
        # An orphan has at least one unseen earlier frame, so c visible frames already make it too long.
        too_long = (length > c) | (~valid & (length >= c))
        self._fail_at(
            too_long, env[seg_first], env_shape,
            lambda j: f"{int(length[j])} consecutive frames "
            f"{'' if bool(valid[j]) else '(plus earlier unseen ones) '}without a goal refresh, more "
            f"than c={c}; the GoalRefresh period must equal c",
        )
        # Only the last segment of an env stream can be unfinished: it is complete when it ends an episode
        # or has c frames (then the next frame must be a refresh); otherwise its next frame is unknown.
        complete = ~env_last[seg_last] | done[seg_last] | (length == c)
        emit = complete & valid

        out = self._gather(work, seg_first, seg_last, seg_id, length, emit, n_seg, device)
        if agent_shape:
            n_agents = math.prod(agent_shape)
            out.set(self.agent_key, env[seg_first[emit]] % n_agents)

        # Commit the new state. An unfinished orphan is dropped, not carried: it is never emitted, and the
        # frames that continue it in the next call start a new orphan there.
        keep = (~complete & valid)[seg_id]
        if keep.any():
            self._carry = {k: v[keep] for k, v in work.items()}
            self._carry_env = env[keep]
        else:
            self._carry = None
            self._carry_env = None
        last_seg = env_last[seg_last]
        expect_refresh = expect_refresh.clone()
        expect_refresh[env[seg_last[last_seg]]] = complete[last_seg]
        self._expect_refresh = expect_refresh
        self._env_shape = env_shape
        return out

    # --------------------------------------------------------------- helpers
    def _parent_batch(self, frames: TensorDictBase, key: NestedKey) -> torch.Size:
        parent = _as_tuple(key)[:-1]
        return frames.get(unravel_key(parent)).batch_size if parent else frames.batch_size

    def _agent_shape(self, frames: TensorDictBase) -> torch.Size:
        """The agent dims ``A`` of the refresh flag's group (batch ``[*E, T, *A]``), else ``()``."""
        return self._parent_batch(frames, self.refresh_key)[frames.batch_dims :]

    def _streams(self, frames: TensorDictBase, key: NestedKey,
                 agent_shape: torch.Size) -> torch.Tensor:
        """``key`` as ``[n_streams * T, *feature]``, streams ordered (env, agent)."""
        v = frames.get(key)
        n_batch = frames.batch_dims
        n_agent = len(agent_shape)
        lead = frames.batch_size + agent_shape
        if n_agent and self._parent_batch(frames, key)[: len(lead)] == lead:
            # [*E, T, *A, *F] -> [*E, *A, T, *F]: time moves behind the agent dims.
            v = v.movedim(n_batch - 1, n_batch - 1 + n_agent)
        elif n_agent:
            # A shared entry [*E, T, *F]: the same value for every agent.
            envs, n_time, feature = frames.batch_size[:-1], frames.batch_size[-1], v.shape[n_batch:]
            v = v.reshape(*envs, *([1] * n_agent), n_time, *feature)
            v = v.expand(*envs, *agent_shape, n_time, *feature)
        return v.reshape(-1, *v.shape[n_batch + n_agent :])

    def _gather(self, work, seg_first, seg_last, seg_id, length, emit, n_seg, device) -> TensorDict:
        c = self.c
        first = seg_first[emit]
        last = seg_last[emit]
        n_out = int(first.shape[0])
        out = TensorDict(batch_size=[n_out], device=None)
        for k in (*self.hi_keys, self.goal_key):
            out.set(k, work[k][first])
        for k in (*self.next_hi_keys, self.done_key, self.terminated_key, self.truncated_key):
            out.set(k, work[k][last])

        # Sum the reward per segment (index_add_ accumulates in frame order, so the sum of a segment is
        # the same whether or not a batch cut it), then keep the emitted ones.
        reward = work[self.reward_key]
        total = reward.new_zeros((n_seg, *reward.shape[1:])).index_add_(0, seg_id, reward)[emit]
        if self.reward_scale != 1.0:
            total = total * self.reward_scale
        out.set(self.reward_key, total)

        # Scatter each emitted frame to (row of its segment in the output, its position in the segment).
        row_of_seg = torch.cumsum(emit.long(), 0) - 1
        frame_emit = emit[seg_id]
        frame_idx = frame_emit.nonzero().squeeze(-1)
        rows = row_of_seg[seg_id[frame_idx]]
        pos = frame_idx - seg_first[seg_id[frame_idx]]
        for k in self.segment_keys:
            v = work[k]
            padded = v.new_zeros((n_out, c, *v.shape[1:]))
            padded[rows, pos] = v[frame_idx]
            out.set(unravel_key((self.segment_prefix, k)), padded)
        seg_length = length[emit]
        out.set(
            self.mask_key,
            torch.arange(c, device=device).expand(n_out, c) < seg_length.unsqueeze(-1),
        )
        out.set(self.length_key, seg_length)
        return out

    @staticmethod
    def _flag(value: torch.Tensor, n_frames: int, key: NestedKey) -> torch.Tensor:
        if value.numel() != n_frames:
            raise ValueError(
                f"{key!r} must hold one flag per frame (shape [..., 1] or [...]), got {tuple(value.shape[1:])} "
                "per frame; per-agent flags belong in their group's sub-tensordict "
                "(batch [*E, T, n_agents])"
            )
        return value.reshape(n_frames).bool()

    @staticmethod
    def _fail_at(bad: torch.Tensor, env_of: torch.Tensor, env_shape: torch.Size,
                 problem: Callable[[int], str]) -> None:
        """A ValueError at the first True of ``bad``, naming its env (``env_of``, flat indices
        into ``env_shape``) and saying ``problem(i)``, ``i`` that position in ``bad``."""
        if not bad.any():
            return
        i = int(bad.nonzero()[0])
        flat = torch.tensor(int(env_of[i]))
        index = tuple(int(k) for k in torch.unravel_index(flat, tuple(env_shape))) if env_shape else "()"
        raise ValueError(f"env {index}: {problem(i)}")

    def __repr__(self) -> str:
        carried = 0 if self._carry_env is None else int(self._carry_env.shape[0])
        return (
            f"{type(self).__name__}(c={self.c}, hi_keys={self.hi_keys}, goal_key={self.goal_key!r}, "
            f"segment_keys={self.segment_keys}, reward_scale={self.reward_scale}, carried_frames={carried})"
        )
