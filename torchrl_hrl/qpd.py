"""QPD assembled: recurrent agent Q networks, the multi-channel critic and a buffer of episodes.

Yang et al., "Q-value Path Decomposition for Deep Multiagent Reinforcement Learning" (ICML
2020), https://arxiv.org/abs/2002.03950.

:func:`make_qpd` builds, for any number of agent groups:

* per group, one Q network shared by the group's agents (:class:`WindowQNetwork`): an LSTM over
  the agent's last ``window`` observations with the agent's one-hot id appended to each, then a
  linear head to the group's actions. The window comes from TorchRL's ``CatFrames``, an env
  transform (:attr:`QPD.make_transforms`); it restarts at every episode start, filled with the
  first observation;
* TorchRL's ``QValueModule`` (greedy action) and ``EGreedyModule`` per group, one ε schedule;
* :class:`~torchrl_hrl.objectives.qpd.QPDLoss` with the multi-channel critic of
  :func:`~torchrl_hrl.objectives.qpd.make_qpd_critic`: the critic learns ``Q_tot`` by TD, its
  path integrated gradients along each episode give every agent its target ``Q_i``;
* a replay buffer of whole episodes, padded to ``max_episode_length`` with a validity mask
  ``("collector", "mask")`` (the layout of TorchRL's ``split_trajectories``).

The buffer keeps observations, not windows (a window is ``window`` times larger): at sampling
time :meth:`QPD.add_windows` rebuilds every step's window, and the next step's, from the stored
episode with TorchRL's ``cat_frames`` functional, the stateless core of ``CatFrames``. The two
agree because every stored episode starts at a reset.

Data layout (TorchRL's multi-agent layout; the team reward and flags at the root)::

    TensorDict(batch_size=[*B])
      <group>: observation [*B, n, obs], observation_window [*B, n, W, obs], action [*B, n, A]
      next: <group>: observation, observation_window; reward [*B, 1], done, terminated [*B, 1]
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase, is_tensor_collection
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Composite, LazyTensorStorage, OneHot, TensorDictReplayBuffer
from torchrl.envs import CatFrames, Compose, UnsqueezeTransform
from torchrl.envs.transforms.functional import cat_frames
from torchrl.modules import EGreedyModule, QValueModule
from torchrl.objectives import SoftUpdate

from torchrl_hrl._checks import check_positive_int
from torchrl_hrl._state import PartsState
from torchrl_hrl.experiment import load_replay_buffer_state, replay_buffer_state
from torchrl_hrl.multiagent_ddpg import group_size
from torchrl_hrl.objectives.qpd import QPDLoss, make_qpd_critic

__all__ = ["QPD", "WindowQNetwork", "make_qpd", "observation_window_transforms"]

#: The entry each group's observation window goes to, beside its observation.
WINDOW_KEY = "observation_window"


class WindowQNetwork(nn.Module):
    """One agent group's Q network, shared by its agents: an LSTM over a window of observations.

    Each agent's window ``[W, obs]`` (oldest first) gets the agent's one-hot id appended to every
    step, so that agents of one group share all parameters and can still act differently; an
    LSTM (``batch_first``) reads the window and a linear layer maps its last output to one value
    per action. All agents and batch entries go through the LSTM in one call.

    Args:
        n_agents (int): the group's agents.
        observation_dim (int): one observation's size.
        n_actions (int): the group's discrete actions.

    Keyword Args:
        hidden_size (int, optional): the LSTM's width. Defaults to ``64``.

    Examples:
        >>> import torch
        >>> net = WindowQNetwork(3, observation_dim=4, n_actions=5, hidden_size=8)
        >>> net(torch.zeros(2, 3, 12, 4)).shape  # [batch, agents, window, obs] -> [batch, agents, actions]
        torch.Size([2, 3, 5])
        >>> values = net(torch.zeros(1, 3, 12, 4))
        >>> bool((values[0, 0] != values[0, 1]).any())  # same input, different agent ids
        True
    """

    def __init__(self, n_agents: int, observation_dim: int, n_actions: int, *,
                 hidden_size: int = 64):
        super().__init__()
        self.n_agents = check_positive_int(n_agents, "n_agents")
        self.observation_dim = check_positive_int(observation_dim, "observation_dim")
        self.lstm = nn.LSTM(observation_dim + n_agents, check_positive_int(hidden_size, "hidden_size"),
                            batch_first=True)
        self.head = nn.Linear(hidden_size, check_positive_int(n_actions, "n_actions"))
        self.register_buffer("agent_ids", torch.eye(n_agents))

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        if window.ndim < 3 or tuple(window.shape[-3::2]) != (self.n_agents, self.observation_dim):
            raise ValueError(f"expected a window [*B, {self.n_agents} agents, W, "
                             f"{self.observation_dim}], got {tuple(window.shape)}")
        *batch, n, w, d = window.shape
        ids = self.agent_ids[:, None, :].expand(*batch, n, w, n)
        steps = torch.cat([window, ids.to(window.dtype)], -1).reshape(-1, w, d + n)
        out, _ = self.lstm(steps)
        return self.head(out[:, -1]).reshape(*batch, n, -1)


def observation_window_transforms(groups: Sequence[str], window: int) -> Compose:
    """The env transforms that write each group's window of its last ``window`` observations.

    ``(group, "observation")`` ``[*B, n, obs]`` is copied to ``(group, "observation_window")``
    with a new axis (``UnsqueezeTransform``) and TorchRL's ``CatFrames`` stacks the last
    ``window`` of them along it: ``[*B, n, window, obs]``, oldest first. At a reset (the env's
    root ``"_reset"``, so partial resets of batched envs work) the window is filled with the
    first observation.

    Args:
        groups (sequence of str): the agent groups.
        window (int): how many observations a window holds.

    Examples:
        >>> import torch
        >>> from torchrl_hrl.envs import make_cooperative_env
        >>> env = make_cooperative_env("spread", seed=0)
        >>> env = env.append_transform(observation_window_transforms(["agent"], 12))
        >>> td = env.rollout(3)
        >>> td["agent", "observation_window"].shape
        torch.Size([3, 3, 12, 18])
        >>> torch.equal(td["agent", "observation_window"][2, :, -3:], td["agent", "observation"].transpose(0, 1))
        True
    """
    keys = [(g, "observation") for g in groups]
    windows = [(g, WINDOW_KEY) for g in groups]
    return Compose(UnsqueezeTransform(-2, in_keys=keys, out_keys=windows),
                   CatFrames(N=window, dim=-2, in_keys=windows, reset_key="_reset"))


def _tensordict_state(td: TensorDictBase) -> dict:
    """A tensordict as plain nested dicts of tensors and its (nested) batch sizes."""
    nested = [[list(k) if isinstance(k, tuple) else [k], list(v.batch_size)]
              for k, v in td.items(include_nested=True) if is_tensor_collection(v)]
    return {"data": td.to_dict(), "batch_size": list(td.batch_size), "nested": nested}


def _tensordict_from_state(state: dict) -> TensorDictBase:
    td = TensorDict(state["data"], batch_size=state["batch_size"])
    for key, size in sorted(state["nested"], key=lambda e: len(e[0])):
        td.get(tuple(key)).batch_size = size
    return td


@dataclass(eq=False)
class QPD(PartsState):
    """What :func:`make_qpd` builds: QPD's agents, critic, losses and episode buffer.

    Attributes:
        policy (TensorDictSequential): what a collector runs: ``greedy_policy`` then
            ``explore``; reads ``(group, "observation_window")``, writes ``(group, "action")``
            (one-hot) for every group. Greedy under
            ``set_exploration_type(ExplorationType.DETERMINISTIC)``.
        greedy_policy (TensorDictSequential): the agents' Q networks (``agent_network``), then a
            ``QValueModule`` per group writing its argmax ``(group, "action")``.
        agent_network (TensorDictSequential): one :class:`WindowQNetwork` per group writing
            ``(group, "action_value")``, the network ``loss`` trains.
        explore (TensorDictSequential): an ``EGreedyModule`` per group; :meth:`extend` anneals
            them all by the frames it gets (one ε for every agent). Each agent of each frame
            draws its own exploration coin.
        loss (QPDLoss): ``loss_critic`` (TD(0) of ``Q_tot`` with a target critic),
            ``loss_critic_end`` (``Q_tot`` at each episode's anchored path end to zero) and
            ``loss_agents`` (each agent's chosen ``Q_i`` against its path-IG credit).
        critic_optimizer (torch.optim.Optimizer): Adam over the critic.
        agent_optimizer (torch.optim.Optimizer): Adam over the agents' networks. The two losses
            reach disjoint parameters, so one backward of their sum serves both optimisers.
        target (SoftUpdate): the target critic, moved by ``tau`` after every update (the TD
            target reads this copy, the agents' credit the current critic). A soft update
            rather than a periodic hard copy: the TD target then drifts smoothly, as in the
            library's other Q learners.
        buffer (TensorDictReplayBuffer): complete episodes, each a row ``[max_episode_length]``
            padded with zeros past its end and masked by ``("collector", "mask")``; holds
            ``keys``. A sample is a batch of episodes.
        make_transforms (Callable[[], Compose]): picklable factory of the env transforms that
            write the windows the policy reads (:func:`observation_window_transforms`); append
            them to every env the policy steps (training, workers, evaluation).
        groups (list of str): the agent groups.
        window (int): observations per window.
        max_episode_length (int): the longest episode the buffer stores.
        max_grad_norm (float): both networks' gradients are clipped to this norm.
        pending (dict): per row of the collector's output, the unfinished episode that a later
            :meth:`extend` completes (collector batches may cut episodes).
        num_updates (int): updates done.
    """

    policy: TensorDictSequential
    greedy_policy: TensorDictSequential
    agent_network: TensorDictSequential
    explore: TensorDictSequential
    loss: QPDLoss
    critic_optimizer: torch.optim.Optimizer
    agent_optimizer: torch.optim.Optimizer
    target: SoftUpdate
    buffer: TensorDictReplayBuffer
    make_transforms: Callable[[], Compose]
    groups: list[str]
    window: int
    max_episode_length: int
    max_grad_norm: float
    pending: dict[int, TensorDictBase] = field(default_factory=dict)
    num_updates: int = 0

    #: Networks and target critic (in ``loss``), optimisers, ε (:meth:`state_dict` adds the
    #: buffer's episodes and the pending ones).
    state_parts = {"loss": "loss", "target": "target", "critic_optimizer": "critic_optimizer",
                   "agent_optimizer": "agent_optimizer", "explore": "explore"}
    state_counters = ("num_updates",)

    @property
    def keys(self) -> list:
        """The per-step entries an episode keeps (what the loss reads, windows aside)."""
        per_group = [k for g in self.groups
                     for k in ((g, "observation"), (g, "action"), ("next", g, "observation"))]
        return [*per_group, ("next", "reward"), ("next", "terminated"), ("next", "done")]

    # ------------------------------------------------------------ data in
    def extend(self, frames: TensorDictBase) -> int:
        """Files the complete episodes of collector output ``[n_envs, T]`` (or ``[T]``).

        Each row is one env's consecutive steps, cut into episodes at ``("next", "done")``;
        a row's unfinished last episode waits in :attr:`pending` for the next call. ε is
        annealed by the number of frames (env steps). Returns the number of episodes filed.
        """
        if frames.batch_dims == 1:
            frames = frames.unsqueeze(0)
        if frames.batch_dims != 2:
            raise ValueError(f"frames must be collector output [n_envs, T] or [T], got batch "
                             f"{tuple(frames.batch_size)}")
        missing = [k for k in self.keys if k not in frames.keys(True)]
        if missing:
            raise ValueError(f"frames lack {missing}: the episodes keep {self.keys}")
        data = frames.select(*self.keys)
        episodes, pending = [], dict(self.pending)
        for row in range(data.shape[0]):  # rows are envs; their unfinished tails differ in length
            steps = data[row]
            if row in pending:
                steps = torch.cat([pending.pop(row), steps], 0)
            done = steps.get(("next", "done")).reshape(steps.shape[0], -1).any(-1)
            ends = (done.nonzero().squeeze(-1) + 1).tolist()
            starts = [0, *ends[:-1]] if ends else []
            episodes += [steps[s:e] for s, e in zip(starts, ends, strict=True)]
            tail = ends[-1] if ends else 0
            if tail < steps.shape[0]:
                pending[row] = steps[tail:].clone()
        too_long = [len(e) for e in [*episodes, *pending.values()]
                    if len(e) > self.max_episode_length]
        if too_long:
            raise ValueError(f"an episode of {max(too_long)} steps exceeds max_episode_length="
                             f"{self.max_episode_length}")
        self.pending = pending
        if episodes:
            self.buffer.extend(torch.stack([self._padded(e) for e in episodes]))
        for explore in self.explore.module:
            explore.step(frames.numel())
        return len(episodes)

    def _padded(self, episode: TensorDictBase) -> TensorDictBase:
        n, length = episode.shape[0], self.max_episode_length
        if n < length:
            episode = torch.cat([episode, episode[:1].expand(length - n).clone().zero_()], 0)
        episode.set(("collector", "mask"), torch.arange(length, device=episode.device) < n)
        return episode

    def add_windows(self, episodes: TensorDictBase) -> TensorDictBase:
        """Writes every step's ``(group, "observation_window")`` and the next step's, in place.

        ``episodes`` is a batch ``[N, T]`` of padded episodes as the buffer stores them, each
        starting at a reset: the windows are those the env's ``CatFrames`` gave while
        collecting (steps past an episode's end get windows of padding).
        """
        for g in self.groups:
            now, nxt = episodes.get((g, "observation")), episodes.get(("next", g, "observation"))
            sequence = torch.cat([now[:, :1], nxt], 1).unsqueeze(-2)  # [N, T + 1, n, 1, obs]
            windows = cat_frames(sequence, self.window, dim=-2, time_dim=-4)
            episodes.set((g, WINDOW_KEY), windows[:, :-1])
            episodes.set(("next", g, WINDOW_KEY), windows[:, 1:])
        return episodes

    def sample(self) -> TensorDictBase:
        """A batch of episodes from the buffer, cut to its longest one, with windows."""
        episodes = self.buffer.sample()
        longest = int(episodes.get(("collector", "mask")).sum(-1).max())
        return self.add_windows(episodes[:, :max(longest, 2)])

    # ------------------------------------------------------------ learning
    def update(self, batch: TensorDictBase | None = None) -> dict[str, float]:
        """One critic step and one agents step on ``batch`` (by default :meth:`sample`).

        ``batch`` is a ``[N, T]`` batch of padded episodes with their windows (:meth:`add_windows`).

        Returns the loss's terms (``loss_critic``, ``loss_agents`` and, with the anchored path
        end, ``loss_critic_end``), ``decomposition_error`` (how far the agents' targets are from
        summing to ``Q_tot(x_t) - Q_tot(x_E)``, relative) and ``q_tot`` (the critic's mean
        ``Q_tot`` over the batch), all before the step; ``{}`` while the buffer holds fewer
        episodes than a batch.
        """
        if batch is None:
            if len(self.buffer) < self.buffer.batch_size:
                return {}
            batch = self.sample()
        out = self.loss(batch)
        total = sum(out.get(k) for k in self.loss.out_keys)
        if not torch.isfinite(total):
            terms = ", ".join(f"{k} {float(out.get(k))}" for k in self.loss.out_keys)
            raise FloatingPointError(f"non-finite QPD loss at update {self.num_updates}: {terms}")
        self.critic_optimizer.zero_grad(set_to_none=True)
        self.agent_optimizer.zero_grad(set_to_none=True)
        total.backward()
        for optimizer in (self.critic_optimizer, self.agent_optimizer):
            params = [p for group in optimizer.param_groups for p in group["params"]]
            nn.utils.clip_grad_norm_(params, self.max_grad_norm)
            optimizer.step()
        self.target.step()
        self.num_updates += 1
        return {k: float(out.get(k).detach()) for k in
                (*self.loss.out_keys, "decomposition_error", "q_tot")}

    # ------------------------------------------------------------ checkpoint
    def state_dict(self) -> dict:
        """What resuming needs: networks, target, optimisers, ε, the buffer and pending episodes."""
        state = super().state_dict()
        state["buffer"] = replay_buffer_state(self.buffer)
        state["pending"] = {str(row): _tensordict_state(td) for row, td in self.pending.items()}
        return state

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        load_replay_buffer_state(self.buffer, state["buffer"])
        self.pending = {int(row): _tensordict_from_state(s) for row, s in state["pending"].items()}


def _trained(params: TensorDictBase) -> list[nn.Parameter]:
    """The parameters among a network's entries (its buffers, e.g. the agent ids, are not)."""
    return [p for p in params.values(True, True) if isinstance(p, nn.Parameter)]


def _check_float(value, name: str, low: float, high: float = math.inf, *,
                 open_low: bool = False) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or not (low < value <= high if open_low else low <= value <= high):
        allowed = f"{'(' if open_low else '['}{low}, {high}]"
        raise ValueError(f"{name} must be a number in {allowed}, got {value!r}")
    return float(value)


def make_qpd(
    observation_spec: Composite,
    action_spec: Composite,
    *,
    groups: Sequence[str],
    window: int = 12,
    hidden_size: int = 64,
    critic_cells: int = 64,
    gamma: float = 0.99,
    end: str = "anchored",
    terminal_at_episode_end: bool = False,
    horizon: int | None = None,
    critic_interactions: bool = False,
    steps_per_segment: int = 8,
    method: str = "gausslegendre",
    agent_lr: float = 5e-4,
    critic_lr: float = 5e-4,
    tau: float = 0.01,
    max_grad_norm: float = 10.0,
    batch_size: int = 32,
    buffer_size: int = 5000,
    max_episode_length: int = 25,
    eps_init: float = 1.0,
    eps_end: float = 0.05,
    anneal_frames: int = 50_000,
    device: torch.device | str = "cpu",
) -> QPD:
    """QPD for the agent groups of a cooperative multi-agent env.

    Args:
        observation_spec (Composite): the env's ``full_observation_spec``, holding ``(group,
            "observation")`` ``[n_agents, obs]`` for every group (after any env batch dims).
        action_spec (Composite): the env's ``full_action_spec``, holding ``(group, "action")``,
            a ``OneHot`` ``[n_agents, n_actions]`` (``PettingZooWrapper(...,
            categorical_actions=False)``).

    Keyword Args:
        groups (sequence of str): the agent groups, e.g. ``["agent"]`` for mpe2's simple_spread
            or ``["speaker", "listener"]``; each gets its own Q network and critic channel.
        window (int): observations per agent window (the authors: 12). Defaults to ``12``.
        hidden_size (int): the agents' LSTM width. Defaults to ``64``.
        critic_cells (int): the critic's layer width. Defaults to ``64``.
        gamma (float): the discount. Defaults to ``0.99``.
        end (str): where each episode's integration path ends, ``"anchored"`` (the authors'
            zero-valued end point) or ``"last_step"`` (see
            :class:`~torchrl_hrl.objectives.qpd.QPDLoss`). Defaults to ``"anchored"``.
        terminal_at_episode_end (bool): the critic's TD target stops at every episode end, a
            time limit's too (it reads ``("next", "done")`` as the terminated flag), as the
            authors' code does on SMAC. With bootstrapping through a truncation, ``Q_tot`` at
            the last step holds the whole discounted tail (about ``r / (1 - gamma)``), which the
            path's last segment then hands to the last actions; without it, ``Q_tot`` is the
            episode's own return to go and the anchored end's zero its true value. Defaults to
            ``False``.
        horizon (int, optional): not in the paper: the agents regress on ``horizon`` segments
            of credit plus their own value there (see
            :class:`~torchrl_hrl.objectives.qpd.QPDLoss`); ``None``, the whole path. Defaults
            to ``None``.
        critic_interactions (bool): not in the paper: every channel's encoder also reads the
            products ``a_i ⊗ o_i`` (:class:`~torchrl_hrl.objectives.qpd.MultiChannelCritic`'s
            ``interaction_actions``). Defaults to ``False``.
        steps_per_segment, method: the path integral's quadrature (see
            :class:`~torchrl_hrl.objectives.qpd.QPDLoss`; the authors use 5 ``"riemann_left"``
            steps). Default to ``8`` and ``"gausslegendre"``.
        agent_lr, critic_lr (float): the two Adam learning rates. Default to ``5e-4``.
        tau (float): the target critic's soft update rate, in ``(0, 1]``. Defaults to ``0.01``.
        max_grad_norm (float): gradient norm clip of each network. Defaults to ``10.0``.
        batch_size (int): episodes per update. Defaults to ``32``.
        buffer_size (int): episodes the buffer keeps. Defaults to ``5000``.
        max_episode_length (int): the longest episode (mpe2's tasks: 25 steps). Defaults to
            ``25``.
        eps_init, eps_end, anneal_frames: ε falls linearly from ``eps_init`` to ``eps_end`` over
            ``anneal_frames`` env frames. Default to ``1.0``, ``0.05`` and ``50_000``.
        device: where the networks and the buffer live. Defaults to the CPU.

    The env must carry the team reward and flags at the root of ``"next"`` (``"reward"``
    ``[*B, 1]``, ``"terminated"``, ``"done"``), e.g. ``make_cooperative_env``, and the
    transforms of :attr:`QPD.make_transforms`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Composite, OneHot, Unbounded
        >>> obs_spec = Composite(team=Composite(observation=Unbounded(shape=(2, 3)), shape=(2,)))
        >>> act_spec = Composite(team=Composite(action=OneHot(4, shape=(2, 4)), shape=(2,)))
        >>> qpd = make_qpd(obs_spec, act_spec, groups=["team"], window=4, batch_size=2,
        ...                max_episode_length=5, hidden_size=8, critic_cells=8)
        >>> T = 5
        >>> frames = TensorDict(team=TensorDict(observation=torch.randn(2, T, 2, 3),
        ...                                     observation_window=torch.randn(2, T, 2, 4, 3),
        ...                                     batch_size=[2, T, 2]), batch_size=[2, T])
        >>> frames = qpd.policy(frames)
        >>> frames["team", "observation_window"].shape, frames["team", "action"].shape
        (torch.Size([2, 5, 2, 4, 3]), torch.Size([2, 5, 2, 4]))
        >>> frames["next", "team", "observation"] = torch.randn(2, T, 2, 3)
        >>> frames["next", "reward"] = torch.randn(2, T, 1)
        >>> frames["next", "terminated"] = torch.zeros(2, T, 1, dtype=torch.bool)
        >>> frames["next", "done"] = torch.arange(T).expand(2, T).unsqueeze(-1) == T - 1
        >>> qpd.extend(frames)  # two complete episodes
        2
        >>> sorted(qpd.update())
        ['decomposition_error', 'loss_agents', 'loss_critic', 'loss_critic_end', 'q_tot']
    """
    if isinstance(groups, str) or not isinstance(groups, Sequence) or not groups:
        raise ValueError(f"groups must be a non-empty list of agent group names, got {groups!r}")
    groups = list(groups)
    if len(set(groups)) != len(groups):
        raise ValueError(f"groups must not repeat a group, got {groups}")
    sizes = {g: group_size(observation_spec, action_spec, g) for g in groups}
    window = check_positive_int(window, "window")
    max_episode_length = check_positive_int(max_episode_length, "max_episode_length")
    if max_episode_length < 2:
        raise ValueError(f"max_episode_length must be >= 2 (QPD needs episodes of at least "
                         f"two steps), got {max_episode_length}")
    agent_lr = _check_float(agent_lr, "agent_lr", 0, open_low=True)
    critic_lr = _check_float(critic_lr, "critic_lr", 0, open_low=True)
    tau = _check_float(tau, "tau", 0, 1, open_low=True)
    max_grad_norm = _check_float(max_grad_norm, "max_grad_norm", 0, open_low=True)
    eps_init = _check_float(eps_init, "eps_init", 0, 1)
    eps_end = _check_float(eps_end, "eps_end", 0, eps_init)
    anneal_frames = check_positive_int(anneal_frames, "anneal_frames")

    agent_network = TensorDictSequential(*[
        TensorDictModule(WindowQNetwork(n, obs, actions, hidden_size=hidden_size).to(device),
                         in_keys=[(g, WINDOW_KEY)], out_keys=[(g, "action_value")])
        for g, (n, obs, actions) in sizes.items()])
    action_dtypes = {g: action_spec[g, "action"].dtype for g in groups}
    # Unbatched specs: the argmax and the exploration then serve any leading batch.
    specs = {g: Composite({g: Composite(
        action=OneHot(actions, shape=(n, actions), dtype=action_dtypes[g], device=device),
        shape=(n,), device=device)}, device=device) for g, (n, _, actions) in sizes.items()}
    greedy_policy = TensorDictSequential(agent_network, *[
        QValueModule(action_value_key=(g, "action_value"), spec=specs[g],
                     out_keys=[(g, "action"), (g, "action_value"), (g, "chosen_action_value")])
        for g in groups])
    explore = TensorDictSequential(*[
        EGreedyModule(specs[g], eps_init, eps_end, anneal_frames, action_key=(g, "action"),
                      device=device) for g in groups])
    critic = make_qpd_critic(
        {g: (n, obs + actions) for g, (n, obs, actions) in sizes.items()},
        num_cells=check_positive_int(critic_cells, "critic_cells"),
        interaction_actions={g: a for g, (_, _, a) in sizes.items()} if critic_interactions else None,
    ).to(device)
    loss = QPDLoss(agent_network, critic, groups=groups, gamma=gamma, end=end, horizon=horizon,
                   steps_per_segment=steps_per_segment, method=method)
    if terminal_at_episode_end:
        loss.set_keys(terminated="done")
    storage = LazyTensorStorage(check_positive_int(buffer_size, "buffer_size"), device=device)
    buffer = TensorDictReplayBuffer(storage=storage,
                                    batch_size=check_positive_int(batch_size, "batch_size"))
    return QPD(
        policy=TensorDictSequential(greedy_policy, explore), greedy_policy=greedy_policy,
        agent_network=agent_network, explore=explore, loss=loss,
        critic_optimizer=torch.optim.Adam(_trained(loss.critic_network_params), lr=critic_lr),
        agent_optimizer=torch.optim.Adam(_trained(loss.agent_network_params), lr=agent_lr),
        target=SoftUpdate(loss, tau=tau), buffer=buffer,
        make_transforms=functools.partial(observation_window_transforms, tuple(groups), window),
        groups=groups, window=window, max_episode_length=max_episode_length,
        max_grad_norm=max_grad_norm)
