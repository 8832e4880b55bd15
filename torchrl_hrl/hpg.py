"""Hierarchical policy gradient on ship steering: subtasks, state mapping, the two learners.

Thesis chapters 4-5 (after Ghavamzadeh & Mahadevan, "Hierarchical Policy Gradient
Algorithms", ICML 2003): a top level chooses, by epsilon-greedy Q-learning over a 20 x 20
tiling of the field, one of two parametrised subtasks, the *diagonal* ((40, 40) -> (140, 140))
and the *horizontal* ((40, 75) -> (100, 75)) move on a 150 x 150 field, rotated by 0, 90, 180
or 270 degrees and (region task) started at one of five distances from its subtarget. Each
subtask is a Gaussian linear policy over CMAC tiles learned by REINFORCE with the optimal
baseline. Calling a subtask maps the ship's state into the subtask's frame (eqs. 4.12-4.14)::

    s = R(alpha) s' + o,   s' = t'_sub + l (s'_sub - t'_sub) / ||s'_sub - t'_sub||,
    o = s - R(alpha) s'

and its course by ``theta' = theta + alpha`` (the turning rate is unchanged).

Everything runs batched over ships: :meth:`HierarchicalShipLearner.run` plays ``n`` top-level
episodes at once in synchronous waves of subtask calls; :meth:`FlatShipLearner.run` plays ``n``
flat episodes at once.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDict

from torchrl_hrl._checks import check_positive_int
from torchrl_hrl.envs.ship_steering import (
    MAX_TURN_RATE,
    TASKS,
    ShipTask,
    ship_step,
    squash_turn_rate,
    wrap_angle,
)
from torchrl_hrl.modules.gaussian_linear import GaussianLinearPolicy
from torchrl_hrl.objectives.reinforce_baseline import ReinforceOptimalBaselineLoss
from torchrl_hrl.objectives.tabular_q import TileQLearning
from torchrl_hrl.transforms.tile_coding import TileCoder

__all__ = [
    "ROTATIONS",
    "SUBTASKS",
    "FlatShipLearner",
    "HierarchicalShipLearner",
    "from_subtask",
    "rotation_matrix",
    "subtask_frame",
    "to_subtask",
]

#: The thesis's two subtasks (section 4.5), on their 150 x 150 field.
SUBTASKS: dict[str, ShipTask] = {"diagonal": TASKS["diagonal"], "horizontal": TASKS["horizontal"]}
#: The rotation parameter of a subtask call, in radians.
ROTATIONS: tuple[float, ...] = (0.0, math.pi / 2, math.pi, 3 * math.pi / 2)


def rotation_matrix(alpha: torch.Tensor) -> torch.Tensor:
    """``[..., 2, 2]`` counter-clockwise rotations ``R(alpha)``."""
    c, s = torch.cos(alpha), torch.sin(alpha)
    return torch.stack((torch.stack((c, -s), -1), torch.stack((s, c), -1)), -2)


def _rotate(m: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return (m @ v.unsqueeze(-1)).squeeze(-1)


def subtask_frame(xy: torch.Tensor, alpha: torch.Tensor, start: torch.Tensor, target: torch.Tensor,
                  distance: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Eqs. 4.13-4.14: the substate position ``s'`` and the offset ``o`` of a subtask call.

    Args:
        xy: ``[..., 2]`` the ship's position in the top-level frame.
        alpha: ``[...]`` the rotation.
        start / target: ``[..., 2]`` the subtask's ``s'_sub`` and ``t'_sub`` (its own frame).
        distance: ``[...]`` ``l``, how far from ``t'_sub`` towards ``s'_sub`` the ship is placed.

    Returns:
        ``(s', o)`` with ``xy == R(alpha) s' + o``.

    Examples:
        >>> import math, torch
        >>> s_local, o = subtask_frame(torch.tensor([500.0, 500.0]), torch.tensor(math.pi / 2),
        ...     torch.tensor([40.0, 75.0]), torch.tensor([100.0, 75.0]), torch.tensor(30.0))
        >>> s_local, o
        (tensor([70., 75.]), tensor([575., 430.]))
    """
    d = start - target
    s_local = target + distance.unsqueeze(-1) * d / d.norm(dim=-1, keepdim=True)
    return s_local, xy - _rotate(rotation_matrix(alpha), s_local)


def to_subtask(state: torch.Tensor, alpha: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """Top-level state ``[..., 4]`` to the subtask frame: ``s' = R(alpha)^T (s - o)``, ``theta' = theta + alpha``."""
    xy = _rotate(rotation_matrix(alpha).transpose(-1, -2), state[..., :2] - offset)
    return torch.cat((xy, wrap_angle(state[..., 2:3] + alpha.unsqueeze(-1)), state[..., 3:]), -1)


def from_subtask(state: torch.Tensor, alpha: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`to_subtask` (eq. 4.12)."""
    xy = _rotate(rotation_matrix(alpha), state[..., :2]) + offset
    return torch.cat((xy, wrap_angle(state[..., 2:3] - alpha.unsqueeze(-1)), state[..., 3:]), -1)


def _state_box(field: float) -> tuple[list[float], list[float]]:
    return [0.0, 0.0, -math.pi, -MAX_TURN_RATE], [field, field, math.pi, MAX_TURN_RATE]


class FlatShipLearner:
    """Flat REINFORCE on the whole field (thesis 5.1.1): a Gaussian linear policy over one tiling.

    Args:
        task: the top-level :class:`ShipTask` (``TASKS["gate"]`` or ``TASKS["region"]``).

    Keyword Args:
        tiles: tiles per dimension of (x, y, theta, theta_dot). Thesis: ``(10, 10, 10, 5)``.
        num_tilings: number of offset tilings. Thesis: 1.
        lr: ``alpha_t = lr * lr_decay ** t`` at update ``t``. Thesis: ``10 * 0.9 ** t``.
        init_std / min_std / learn_std: the Gaussian's ``sigma``.
        reward_scale: factor on the squared distances of eq. 4.11.
        generator: ``torch.Generator`` for starts and exploration.

    Examples:
        >>> import torch
        >>> from torchrl_hrl.envs.ship_steering import ShipTask
        >>> g = torch.Generator().manual_seed(0)
        >>> flat = FlatShipLearner(ShipTask(goal="gate", max_steps=50), generator=g)
        >>> stats = flat.run(8)
        >>> sorted(stats), flat.num_updates
        (['grad_norm', 'lr', 'return_mean', 'steps', 'success'], 1)
    """

    def __init__(self, task: ShipTask, *, tiles: Sequence[int] = (10, 10, 10, 5), num_tilings: int = 1,
                 lr: float = 10.0, lr_decay: float = 0.9, init_std: float = 1.0, min_std: float = 0.05,
                 learn_std: bool = True, reward_scale: float | None = None,
                 generator: torch.Generator | None = None):
        if not isinstance(task, ShipTask):
            raise TypeError(f"task must be a ShipTask, got {type(task).__name__}")
        if not lr > 0 or not 0 < lr_decay <= 1:
            raise ValueError(f"need lr > 0 and 0 < lr_decay <= 1, got lr={lr}, lr_decay={lr_decay}")
        self.task = task
        self.generator = generator
        self.coder = TileCoder(*_state_box(task.field_size), list(tiles), num_tilings=num_tilings)
        self.policy = GaussianLinearPolicy(self.coder.num_features, init_std=init_std, min_std=min_std,
                                           learn_std=learn_std, generator=generator)
        self.loss = ReinforceOptimalBaselineLoss(self.policy)
        self.lr, self.lr_decay = float(lr), float(lr_decay)
        self.reward_scale = 1.0 / task.field_size**2 if reward_scale is None else float(reward_scale)
        self.num_updates = 0

    @torch.no_grad()
    def rollout(self, n: int, *, deterministic: bool = False) -> tuple[TensorDict, dict[str, float]]:
        """``n`` episodes at once: the ``[n, T]`` episodes and their statistics.

        Only the ships still sailing are stepped (rows are compacted as episodes end).
        """
        task, coder, policy = self.task, self.coder, self.policy
        state = task.sample_start(check_positive_int(n, "n"), self.generator)
        rows = torch.arange(n)
        success = torch.zeros(n, dtype=torch.bool)
        ret_all = torch.zeros(n, dtype=torch.float64)
        ret = torch.zeros(n, dtype=torch.float64)
        log_rows, log_idx, log_act = [], [], []
        steps = 0
        for t in range(task.max_steps):
            if rows.numel() == 0:
                break
            idx = coder(state)
            raw = policy.sample(idx, deterministic)
            nxt = ship_step(state, squash_turn_rate(raw))
            hit = task.success(state[:, :2], nxt[:, :2])
            term = hit | task.out_of_bounds(nxt[:, :2])
            pad = term.double() * float(task.max_steps - t - 1)
            ret -= task.sq_distance(nxt[:, :2]).double() * self.reward_scale * (1 + pad)
            log_rows.append(rows)
            log_idx.append(idx)
            log_act.append(raw)
            steps += rows.numel()
            if t == task.max_steps - 1:
                term = torch.ones_like(term)
            if term.any():
                ended = rows[term]
                success[ended] = hit[term]
                ret_all[ended] = ret[term]
                keep = ~term
                rows, state, ret = rows[keep], nxt[keep], ret[keep]
            else:
                state = nxt
        episodes = _scatter_episodes(n, coder.num_tilings, log_rows, log_idx, log_act, ret_all.float())
        return episodes, {"success": success.float().mean().item(), "return_mean": ret_all.mean().item(),
                          "steps": float(steps)}

    def update(self, episodes: TensorDict) -> dict[str, float]:
        """One normalised gradient step with ``alpha_t = lr * lr_decay ** t``."""
        stats = self.loss.estimate(episodes)
        alpha = self.lr * self.lr_decay**self.num_updates
        with torch.no_grad():
            g = stats["gradient"]
            self.policy.weight += alpha * g[: self.policy.num_features]
            if self.policy.learn_std:
                self.policy.std += alpha * g[-1]
            self.policy.project_()
        self.num_updates += 1
        return {"grad_norm": stats["grad_norm"].item(), "lr": alpha}

    def run(self, n: int, *, learn: bool = True, deterministic: bool = False) -> dict[str, float]:
        """Play ``n`` episodes and (``learn``) take one gradient step on them."""
        episodes, stats = self.rollout(n, deterministic=deterministic)
        if learn:
            stats.update(self.update(episodes))
        return stats

    def state_dict(self) -> dict:
        return {"policy": _cloned(self.policy.state_dict()), "num_updates": self.num_updates}

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.num_updates = int(state["num_updates"])


class HierarchicalShipLearner:
    """The thesis's hierarchical learner (5.1.2, 5.2): Q-learning over subtask calls, REINFORCE below.

    Args:
        task: the top-level :class:`ShipTask` (``TASKS["gate"]`` or ``TASKS["region"]``).

    Keyword Args:
        num_distances: start distances per subtask call (``l = L * k / num_distances``,
            ``k = num_distances .. 1``); thesis: 1 for the gate, 5 for the region task.
        stop_low_on_success: end the running subtask as soon as the top-level goal is reached
            (thesis: the region task does, the gate task lets the subtask finish).
        max_calls: subtask calls per top-level episode. Thesis: 10.
        top_tiles: tiling of (x, y) for Q-learning. Thesis: ``(20, 20)``.
        top_tilings: offset tilings at the top level (linear Q over all of them). Thesis: 1.
        epsilon / q_lr / gamma: the top level's exploration (thesis: 0.2), step size and discount.
        low_tiles / low_tilings: the subtasks' tiling of (x', y', theta', theta_dot).
            Thesis: ``(5, 5, 10, 5)`` with 3 offsets.
        low_batch: episodes per subtask gradient (thesis: 500); all buffered episodes,
            at least this many, are used at once.
        low_lr: the subtasks' constant normalised step (thesis: 1).
        low_max_steps: a subtask call ends after this many steps (thesis: 600), within
            ``radius`` of its subtarget or on leaving its 150 x 150 field.
        init_std / min_std / learn_std: the subtasks' Gaussian ``sigma``.
        generator: ``torch.Generator`` for starts, exploration and subtask noise.

    Examples:
        >>> import torch
        >>> from torchrl_hrl.envs.ship_steering import TASKS
        >>> h = HierarchicalShipLearner(TASKS["region"], num_distances=5, low_batch=4, low_max_steps=20,
        ...                             max_calls=2, generator=torch.Generator().manual_seed(0))
        >>> h.num_actions
        40
        >>> stats = h.run(6)
        >>> 0.0 <= stats["success"] <= 1.0, stats["calls"] <= 2.0
        (True, True)
    """

    def __init__(self, task: ShipTask, *, subtasks: Sequence[str] = ("diagonal", "horizontal"),
                 num_distances: int = 1, stop_low_on_success: bool | None = None, max_calls: int = 10,
                 top_tiles: Sequence[int] = (20, 20), top_tilings: int = 1, epsilon: float = 0.2,
                 q_lr: float = 0.2, gamma: float = 1.0,
                 low_tiles: Sequence[int] = (5, 5, 10, 5), low_tilings: int = 3, low_batch: int = 500,
                 low_lr: float = 1.0, low_max_steps: int = 600, init_std: float = 1.0, min_std: float = 0.05,
                 learn_std: bool = True, generator: torch.Generator | None = None):
        if not isinstance(task, ShipTask):
            raise TypeError(f"task must be a ShipTask, got {type(task).__name__}")
        unknown = [s for s in subtasks if s not in SUBTASKS]
        if unknown or not subtasks:
            raise ValueError(f"subtasks must name some of {sorted(SUBTASKS)}, got {list(subtasks)}")
        if not low_lr > 0:
            raise ValueError(f"low_lr must be > 0, got {low_lr}")
        self.task = task
        self.subtask_names = list(subtasks)
        self.subtasks = [SUBTASKS[s] for s in subtasks]
        field = self.subtasks[0].field_size
        if any(s.field_size != field for s in self.subtasks):
            raise ValueError("all subtasks must share one field size")
        self.num_distances = check_positive_int(num_distances, "num_distances")
        self.max_calls = check_positive_int(max_calls, "max_calls")
        self.low_batch = check_positive_int(low_batch, "low_batch")
        self.low_max_steps = check_positive_int(low_max_steps, "low_max_steps")
        self.stop_low_on_success = task.goal == "region" if stop_low_on_success is None else bool(stop_low_on_success)
        self.generator = generator
        self.num_actions = len(self.subtasks) * len(ROTATIONS) * self.num_distances
        self.top_coder = TileCoder([0.0, 0.0], [task.field_size] * 2, list(top_tiles), num_tilings=top_tilings)
        self.q = TileQLearning(self.top_coder.num_features, self.num_actions, lr=q_lr, gamma=gamma,
                               epsilon=epsilon, generator=generator)
        self.low_coder = TileCoder(*_state_box(field), list(low_tiles), num_tilings=low_tilings)
        self.policies = torch.nn.ModuleList(
            GaussianLinearPolicy(self.low_coder.num_features, init_std=init_std, min_std=min_std,
                                 learn_std=learn_std, generator=generator) for _ in self.subtasks)
        self.losses = [ReinforceOptimalBaselineLoss(p) for p in self.policies]
        self.optimizers = [torch.optim.SGD(p.parameters(), lr=low_lr) for p in self.policies]
        self.low_lr = float(low_lr)
        self.top_scale = 1.0 / task.field_size**2
        self.low_scale = 1.0 / field**2
        self.low_field = field
        self._starts = torch.tensor([s.start for s in self.subtasks])
        self._targets = torch.tensor([s.target for s in self.subtasks])
        self._radius = torch.tensor([s.radius for s in self.subtasks])
        self.buffers: list[list[TensorDict]] = [[] for _ in self.subtasks]
        self.low_updates = [0] * len(self.subtasks)

    def top_features(self, xy: torch.Tensor) -> torch.Tensor:
        """The top level's active tiles ``[n, K]`` for positions ``[n, 2]``."""
        return self.top_coder(xy)

    def decode(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Top-level action -> (subtask index, rotation index, distance index ``0`` = farthest)."""
        nd, nr = self.num_distances, len(ROTATIONS)
        return action // (nr * nd), (action // nd) % nr, action % nd

    def _buffer(self, k: int, episodes: TensorDict) -> dict[str, float]:
        """Store subtask ``k``'s episodes; one gradient step once ``low_batch`` are buffered.

        All buffered episodes come from the current weights (the buffer empties at each step).
        """
        if episodes.shape[0]:
            self.buffers[k].append(episodes)
        if sum(e.shape[0] for e in self.buffers[k]) < self.low_batch:
            return {}
        t = max(e.shape[1] for e in self.buffers[k])
        batch = torch.cat([_pad(e, t) for e in self.buffers[k]], 0)
        self.buffers[k] = []
        opt, policy = self.optimizers[k], self.policies[k]
        with torch.enable_grad():
            opt.zero_grad(set_to_none=True)
            out = self.losses[k](batch)
            out["loss_reinforce"].backward()
            opt.step()
        policy.project_()
        self.low_updates[k] += 1
        return {f"low_return_{self.subtask_names[k]}": out["return_mean"].item()}

    @torch.no_grad()
    def _call_subtask(self, state, active, sub, rot, dist, explore):
        """One batched subtask call for the ``active`` ships: the new top-level states, flags and episodes.

        The ship is placed in the subtask's frame by eqs. 4.12-4.14 and sails there; only the
        ships still running are stepped (rows are compacted as calls end).
        """
        n, tmax, k = state.shape[0], self.low_max_steps, self.low_coder.num_tilings
        alpha = torch.tensor(ROTATIONS)[rot]
        start, target = self._starts[sub], self._targets[sub]
        length = (start - target).norm(dim=-1)
        l_call = length * (self.num_distances - dist).float() / self.num_distances
        s_local, offset = subtask_frame(state[:, :2], alpha, start, target, l_call)
        local_all = torch.cat((s_local, to_subtask(state, alpha, offset)[:, 2:]), -1)  # the exact position
        nf = self.low_coder.num_features
        weights = torch.cat([p.weight.detach() for p in self.policies])
        std_all = torch.stack([p.std.detach() for p in self.policies])[sub]
        log_rows, log_idx, log_act = [], [], []
        ret_all = torch.zeros(n, dtype=torch.float64)
        top_hit = torch.zeros(n, dtype=torch.bool)
        world_out = torch.zeros(n, dtype=torch.bool)
        reached = torch.zeros(n, dtype=torch.bool)
        final = local_all.clone()
        rows = active.nonzero().squeeze(-1)
        local, tgt, xy = local_all[rows], target[rows], state[rows, :2]
        c, s, off = torch.cos(alpha[rows]), torch.sin(alpha[rows]), offset[rows]
        idx_shift = (sub[rows] * nf).unsqueeze(-1)
        std, radius2 = std_all[rows], self._radius[sub[rows]] ** 2
        ret = torch.zeros(rows.numel(), dtype=torch.float64)
        steps = 0
        for t in range(tmax):
            if rows.numel() == 0:
                break
            idx = self.low_coder(local)
            raw = weights[idx + idx_shift].sum(-1)
            if explore:
                raw = raw + std * torch.randn(rows.numel(), generator=self.generator)
            nxt = ship_step(local, squash_turn_rate(raw))
            x, y = nxt[:, 0], nxt[:, 1]
            nxt_xy = torch.stack((c * x - s * y, s * x + c * y), -1) + off
            hit = self.task.success(xy, nxt_xy)
            out_world = self.task.out_of_bounds(nxt_xy)
            d2 = (nxt[:, :2] - tgt).square().sum(-1)
            at_sub = d2 <= radius2
            out_sub = ((nxt[:, :2] < 0) | (nxt[:, :2] > self.low_field)).any(-1)
            term = at_sub | out_sub | out_world
            if self.stop_low_on_success:
                term = term | hit
            ret -= d2.double() * self.low_scale * (1 + term.double() * float(tmax - t - 1))
            log_rows.append(rows)
            log_idx.append(idx)
            log_act.append(raw)
            steps += rows.numel()
            if hit.any():
                top_hit[rows[hit]] = True
            if t == tmax - 1:
                term = torch.ones_like(term)
            if term.any():
                ended = rows[term]
                final[ended] = nxt[term]
                ret_all[ended] = ret[term]
                world_out[ended] = out_world[term]
                reached[ended] = at_sub[term]
                keep = ~term
                rows, local, tgt, xy = rows[keep], nxt[keep], tgt[keep], nxt_xy[keep]
                c, s, off, idx_shift = c[keep], s[keep], off[keep], idx_shift[keep]
                std, radius2, ret = std[keep], radius2[keep], ret[keep]
            else:
                local, xy = nxt, nxt_xy
        new_state = torch.where(active.unsqueeze(-1), from_subtask(final, alpha, offset), state)
        episodes = _scatter_episodes(n, k, log_rows, log_idx, log_act, ret_all.float())
        return new_state, top_hit, world_out, reached, episodes, steps

    def run(self, n: int, *, learn: bool = True, explore: bool = True) -> dict[str, float]:
        """Play ``n`` top-level episodes at once, in synchronous waves of subtask calls.

        With ``learn``, after each wave the top level takes one batched Q-learning step on the
        wave's transitions and each subtask takes a REINFORCE step once ``low_batch`` of its
        episodes are buffered. Returns the episodes' statistics.
        """
        n = check_positive_int(n, "n")
        state = self.task.sample_start(n, self.generator)
        active = torch.ones(n, dtype=torch.bool)
        success = torch.zeros(n, dtype=torch.bool)
        calls = torch.zeros(n)
        ret = torch.zeros(n, dtype=torch.float64)
        low_calls = torch.zeros(len(self.subtasks))
        low_reached = torch.zeros(len(self.subtasks))
        stats: dict[str, float] = {}
        steps = 0
        for c in range(self.max_calls):
            if not active.any():
                break
            top_idx = self.top_features(state[:, :2])
            action = self.q.act(top_idx, None if explore else 0.0)
            sub, rot, dist = self.decode(action)
            state, hit, world_out, reached, episodes, k_steps = self._call_subtask(
                state, active, sub, rot, dist, explore)
            steps += k_steps
            calls += active.float()
            term = (hit | world_out) & active
            d2 = self.task.sq_distance(state[:, :2]).double() * self.top_scale
            # eq. 4.11 at the top level: an early end repeats the last distance for the calls left
            reward = -d2 * (1 + torch.where(term, float(self.max_calls - c - 1), 0.0).double())
            ret += torch.where(active, reward, torch.zeros_like(reward))
            for k in range(len(self.subtasks)):
                rows = active & (sub == k)
                low_calls[k] += rows.sum()
                low_reached[k] += (reached & rows).sum()
                if learn:
                    stats.update(self._buffer(k, episodes[rows]))
            if learn:
                m = int(active.sum())
                last = c == self.max_calls - 1
                self.q(TensorDict(
                    features=top_idx[active], action=action[active],
                    next=TensorDict(reward=reward[active].float(), features=self.top_features(state[active, :2]),
                                    terminated=term[active] | last, batch_size=[m]),
                    batch_size=[m]))
            success |= hit & active
            active &= ~term
        out = {"success": success.float().mean().item(), "calls": calls.mean().item(),
               "return_mean": ret.mean().item(), "steps": float(steps)}
        for k, name in enumerate(self.subtask_names):
            out[f"low_success_{name}"] = (low_reached[k] / low_calls[k].clamp_min(1)).item()
            out[f"low_updates_{name}"] = float(self.low_updates[k])
        out.update(stats)
        return out

    def state_dict(self) -> dict:
        return {"q": _cloned(self.q.state_dict()), "policies": _cloned(self.policies.state_dict()),
                "low_updates": list(self.low_updates),
                "buffers": [[e.to_dict() for e in b] for b in self.buffers]}

    def load_state_dict(self, state: dict) -> None:
        self.q.load_state_dict(state["q"])
        self.policies.load_state_dict(state["policies"])
        self.low_updates = [int(u) for u in state["low_updates"]]
        self.buffers = [[TensorDict(e, batch_size=e["mask"].shape) for e in b] for b in state["buffers"]]


def _scatter_episodes(n: int, k: int, rows: list[torch.Tensor], index: list[torch.Tensor],
                      action: list[torch.Tensor], returns: torch.Tensor) -> TensorDict:
    """``[n, T]`` episodes from per-step logs of the running rows (compacted) and their data."""
    t = max(len(rows), 1)
    feats = torch.zeros(n, t, k, dtype=torch.long)
    act = torch.zeros(n, t)
    mask = torch.zeros(n, t, dtype=torch.bool)
    if rows:
        r = torch.cat(rows)
        steps = torch.repeat_interleave(torch.arange(len(rows)), torch.tensor([x.numel() for x in rows]))
        feats[r, steps] = torch.cat(index)
        act[r, steps] = torch.cat(action)
        mask[r, steps] = True
    return TensorDict(features=feats, action=act.unsqueeze(-1), mask=mask,
                      episode_return=returns.unsqueeze(-1).expand(n, t), batch_size=[n, t])


def _cloned(state: dict) -> dict:
    """A snapshot of a module's state dict (its tensors keep changing in place while training)."""
    return {k: v.detach().clone() for k, v in state.items()}


def _pad(episodes: TensorDict, t: int) -> TensorDict:
    """Pad a ``[n, T0]`` batch of episodes to ``[n, t]`` with masked-out steps."""
    n, t0 = episodes.shape
    if t0 == t:
        return episodes
    extra = TensorDict(
        features=torch.zeros(n, t - t0, episodes["features"].shape[-1], dtype=torch.long),
        action=torch.zeros(n, t - t0, 1), mask=torch.zeros(n, t - t0, dtype=torch.bool),
        episode_return=episodes["episode_return"][:, :1].expand(n, t - t0), batch_size=[n, t - t0])
    return torch.cat([episodes, extra], 1)
