"""IGASIL: independent DDPG learners that imitate their own best joint trajectories.

Hao, Wang, Fu, Yan, Jiang, Wang, Taylor, Lu, "Independent Generative Adversarial Self-Imitation
Learning in Cooperative Multiagent Systems" (AAMAS 2019), https://arxiv.org/abs/1909.11468.

Each agent ``i`` keeps, beside its replay buffer, a good-trajectory buffer: the ``K`` episodes in
which *its* return was highest, whose stored returns decay a little on every inserted episode so
that stale "good" episodes age out. A discriminator per agent is trained off-policy to tell that
agent's good-trajectory pairs ``(o_i, a_i)`` from pairs of its replay buffer (not fresh rollouts),
with label smoothing; each good pair is weighted by ``beta ** (steps to its episode's end)`` with
``beta`` ramped from 0.8 to 1 over training (sub-curriculum experience replay: the steps that lead
straight to a good outcome are imitated first). The episodes can be ranked by another per-agent
entry than the reward the agents learn from (``rank_key``: a task's payoff, the reward being shaped). The agent's DDPG then trains on
``r' = r + lambda r_imit``, ``r_imit = log D - log(1 - D)``, with ``lambda`` ramped up from 0.
Everything is batched over agents: the discriminators, like the actors and critics, are one
:class:`~torchrl.modules.MultiAgentMLP` of stacked per-agent networks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_hrl._state import PartsState
from torchrl_hrl.data.trajectory_buffer import TopKTrajectoryBuffer
from torchrl_hrl.modules.discriminator import Discriminator
from torchrl_hrl.multiagent_ddpg import MultiAgentDDPG, group_keys
from torchrl_hrl.transforms.discriminator_reward import REWARD_FORMS, DiscriminatorReward

__all__ = ["IGASIL", "SelfImitationSettings", "make_igasil", "linear_ramp"]


def linear_ramp(start: float, end: float, frames: int, frame: int) -> float:
    """``start`` at frame 0, ``end`` from frame ``frames`` on, linear between."""
    if frames <= 0:
        return float(end)
    return float(start + (end - start) * min(1.0, frame / frames))


@dataclass(frozen=True)
class SelfImitationSettings:
    """IGASIL's settings beside DDPG's.

    Attributes:
        capacity (int): ``K``, the episodes each agent's good-trajectory buffer keeps (32).
        priority_decay (float): each stored return loses this fraction of its magnitude once per
            :meth:`IGASIL.extend` in which an episode ended (0.01; the source: per inserted episode).
        subtrajectory_length (int or None): rank pieces of this many steps instead of whole
            episodes (the sub-trajectory buffer); ``None``: whole episodes.
        discriminator_cells (tuple of int): hidden layers of each agent's discriminator.
        discriminator_lr (float): its Adam learning rate.
        discriminator_batch_size (int): good pairs per agent per discriminator update.
        label_smoothing (float): ``eps``; targets ``1 - eps / 2`` (good) and ``eps / 2`` (replay),
            the rule of TensorFlow's ``sigmoid_cross_entropy(label_smoothing=eps)`` (0.1).
        step_discount (float): ``beta`` at the start; good pairs weigh ``beta ** steps_to_end`` (0.8).
        curriculum_frames (int): frames over which ``beta`` rises to 1.
        imitation_coef (float): ``lambda`` once ramped.
        imitation_ramp_frames (int): frames over which ``lambda`` rises from 0.
        reward_form (str): one of ``REWARD_FORMS``; ``"logit"`` is ``log D - log(1 - D)``,
            ``"neg_log_one_minus_expert_prob"`` with ``clip`` the survival-bonus form.
        clip (tuple of float or None): bounds on ``r_imit`` before ``lambda``.
        center (bool): subtract each agent's mean ``r_imit`` over the replay sample (after
            clipping), so that the imitation reward has no per-step offset, only its differences
            between pairs (not in the source; :class:`DiscriminatorReward`'s ``center``).
        rank_key (NestedKey or None): the per-agent entry under ``"next"`` whose sum over an
            episode ranks the good-trajectory buffers (e.g. a task payoff in the infos while the
            agents learn from a shaped reward); ``None``: the group's reward.
        min_return (float or None): only episodes whose ranking return exceeds it enter a
            good-trajectory buffer (e.g. 0 with a sparse payoff: IGASIL then imitates only
            episodes that earned something, and is plain DDPG until one did); ``None``: any.
    """

    capacity: int = 32
    priority_decay: float = 0.01
    subtrajectory_length: int | None = None
    discriminator_cells: tuple[int, ...] = (64, 64)
    discriminator_lr: float = 1e-3
    discriminator_batch_size: int = 256
    label_smoothing: float = 0.1
    step_discount: float = 0.8
    curriculum_frames: int = 100_000
    imitation_coef: float = 1.0
    imitation_ramp_frames: int = 100_000
    reward_form: str = "logit"
    clip: tuple[float, float] | None = None
    center: bool = False
    rank_key: NestedKey | None = None
    min_return: float | None = None

    def __post_init__(self):
        for name in ("capacity", "discriminator_batch_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        for name in ("curriculum_frames", "imitation_ramp_frames"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be an int >= 0, got {value!r}")
        bounds = {"priority_decay": (0.0, 1.0, True), "label_smoothing": (0.0, 1.0, True),
                  "step_discount": (0.0, 1.0, False)}
        for name, (low, high, low_closed) in bounds.items():
            value = getattr(self, name)
            ok = isinstance(value, (int, float)) and math.isfinite(value) and value <= high and (
                value >= low if low_closed else value > low)
            if not ok:
                side = "[" if low_closed else "("
                raise ValueError(f"{name} must be in {side}{low}, {high}], got {value!r}")
        if not (math.isfinite(self.imitation_coef) and self.imitation_coef >= 0):
            raise ValueError(f"imitation_coef must be >= 0, got {self.imitation_coef!r}")
        if self.reward_form not in REWARD_FORMS:
            raise ValueError(f"reward_form must be one of {REWARD_FORMS}, got {self.reward_form!r}")


@dataclass(eq=False)
class IGASIL(PartsState):
    """What :func:`make_igasil` builds: a :class:`MultiAgentDDPG` beside self-imitation.

    Attributes:
        ddpg (MultiAgentDDPG): the agents' independent DDPG (its policy is the acting policy).
        buffers (list of TopKTrajectoryBuffer): agent ``i``'s good trajectories, ranked by its return.
        discriminator (Discriminator): one network per agent (``n_agents``, unshared parameters).
        optimizer (torch.optim.Optimizer): Adam over the discriminators.
        reward (DiscriminatorReward): writes ``r + lambda r_imit`` in place of each agent's
            reward in a replay sample (never in the stored transitions).
        settings (SelfImitationSettings): the settings above.
        generator (torch.Generator or None): the good-pair draws' (the global RNG by default).
        frames (int): env frames seen, which drive the two ramps.
    """

    ddpg: MultiAgentDDPG
    buffers: list[TopKTrajectoryBuffer]
    discriminator: Discriminator
    optimizer: torch.optim.Optimizer
    reward: DiscriminatorReward
    settings: SelfImitationSettings
    generator: torch.Generator | None = None
    frames: int = 0
    _good: TensorDictBase | None = field(default=None, repr=False)

    state_parts = {"ddpg": "ddpg", "discriminator": "discriminator", "optimizer": "optimizer"}
    state_counters = ("frames",)

    @property
    def policy(self):
        return self.ddpg.policy

    @property
    def imitation_coef(self) -> float:
        s = self.settings
        return linear_ramp(0.0, s.imitation_coef, s.imitation_ramp_frames, self.frames)

    @property
    def step_discount(self) -> float:
        s = self.settings
        return linear_ramp(s.step_discount, 1.0, s.curriculum_frames, self.frames)

    def extend(self, frames: TensorDictBase) -> None:
        """Collector output ``[T]`` or ``[N, T]`` into the replay and the good-trajectory buffers."""
        self.ddpg.extend(frames)
        for buffer in self.buffers:
            seen = buffer.episodes_seen
            buffer.extend(frames)
            buffer.decay_returns(int(buffer.episodes_seen > seen))
        self.frames += frames.numel()
        self._good = self._stack_good_episodes()

    def _stack_good_episodes(self) -> TensorDictBase | None:
        """Agent ``i``'s column of agent ``i``'s kept episodes, ``[n_agents, K, L]`` (padded with
        invalid steps), so that :meth:`good_pairs` draws for every agent in one op; ``None`` while
        a buffer is empty. Rebuilt when episodes come in, not at every update."""
        if not all(len(b) for b in self.buffers):
            return None
        group, capacity = self.ddpg.group, self.settings.capacity
        columns = []
        for i, buffer in enumerate(self.buffers):
            eps = buffer.episodes()
            column = eps.get("steps").get(group)[:, :, i].select("observation", "action")
            column.set("length", eps.get("length").unsqueeze(-1).expand(column.shape))
            column.set("valid", eps.get("mask"))
            if len(eps) < capacity:
                pad = column[:1].expand(capacity - len(eps), column.shape[1]).clone().zero_()
                column = torch.cat([column, pad], 0)
            columns.append(column)
        return torch.stack(columns, 0)

    def ready(self) -> bool:
        return self.ddpg.ready() and self._good is not None

    def good_pairs(self, batch_size: int) -> TensorDictBase:
        """``[batch_size, n_agents]``: agent ``i``'s pairs drawn from agent ``i``'s good trajectories.

        Carries ``"weight" = beta ** steps_to_end`` (``beta`` as ramped now).
        """
        good = self._good
        if good is None:
            raise RuntimeError("a good-trajectory buffer is empty")
        n, K, L = good.shape
        flat = good.reshape(n, K * L)
        pick = torch.multinomial(flat.get("valid").float(), batch_size, replacement=True,
                                 generator=self.generator)  # [n, B], every agent at once
        pairs = flat.select("observation", "action", "length").apply(
            lambda t: t.gather(1, pick.view(n, batch_size, *[1] * (t.ndim - 2))
                               .expand(n, batch_size, *t.shape[2:])),
            batch_size=[n, batch_size])
        steps_to_end = pairs.get("length") - 1 - pick % L
        pairs.set("weight", (self.step_discount ** steps_to_end.float()).unsqueeze(-1))
        return pairs.exclude("length").transpose(0, 1)

    def train_discriminator(self, replay: TensorDictBase) -> dict[str, float]:
        """One Adam step: good pairs (weighted) against the replay sample's pairs, per agent."""
        keys = group_keys(self.ddpg.group)
        good = self.good_pairs(self.settings.discriminator_batch_size)
        d = self.discriminator
        eps = self.settings.label_smoothing
        z_good = d.logit(good.get("observation"), good.get("action"))
        z_replay = d.logit(replay.get(keys["observation"]), replay.get(keys["action"]))
        loss_good = F.binary_cross_entropy_with_logits(
            z_good, torch.full_like(z_good, 1.0 - eps / 2), weight=good.get("weight"))
        loss_replay = F.binary_cross_entropy_with_logits(z_replay, torch.full_like(z_replay, eps / 2))
        loss = loss_good + loss_replay
        if not torch.isfinite(loss):
            raise FloatingPointError(f"discriminator loss is {loss.item()} (not finite)")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        with torch.no_grad():
            d_good, d_replay = torch.sigmoid(z_good), torch.sigmoid(z_replay)
        return {"loss_discriminator": loss.item(), "d_good": d_good.mean().item(),
                "d_replay": d_replay.mean().item()}

    def shaped(self, batch: TensorDictBase) -> TensorDictBase:
        """``batch`` with each agent's reward replaced by ``r + lambda r_imit`` (lambda as ramped now)."""
        self.reward.coef = self.imitation_coef
        return self.reward(batch)

    def update(self) -> dict[str, float]:
        """Discriminator step, then DDPG on the shaped replay sample (plain DDPG until every
        agent's good-trajectory buffer holds an episode)."""
        if not self.ddpg.ready():
            return {}
        batch = self.ddpg.sample()
        if self._good is None:
            return self.ddpg.learn(batch)
        metrics = self.train_discriminator(batch)
        reward_key = ("next", *group_keys(self.ddpg.group)["reward"])
        env_reward = batch.get(reward_key).mean().item()
        shaped = self.shaped(batch)
        metrics.update(self.ddpg.learn(shaped))
        metrics.update(imitation_coef=self.imitation_coef, step_discount=self.step_discount,
                       shaped_reward=shaped.get(reward_key).mean().item(), env_reward=env_reward,
                       good_return=max(max(b.returns()) for b in self.buffers))
        return metrics

    def state_dict(self) -> dict:
        return {**super().state_dict(), "buffers": [b.state_dict() for b in self.buffers]}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        for buffer, s in zip(self.buffers, state["buffers"], strict=True):
            buffer.load_state_dict(s)
        self._good = self._stack_good_episodes()


def make_igasil(
    ddpg: MultiAgentDDPG,
    *,
    max_episode_length: int,
    settings: SelfImitationSettings | None = None,
    generator: torch.Generator | None = None,
) -> IGASIL:
    """IGASIL on top of independent DDPG learners built by :func:`~torchrl_hrl.multiagent_ddpg.make_multiagent_ddpg`.

    Args:
        ddpg (MultiAgentDDPG): the learners (independent critics, as IGASIL's agents learn
            without seeing each other; a MADDPG learner is refused).

    Keyword Args:
        max_episode_length (int): the longest episode the good-trajectory buffers can store.
        settings (SelfImitationSettings, optional): defaults to the source's settings.
        generator (torch.Generator, optional): for the good-trajectory draws.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Composite, OneHot, Unbounded
        >>> from torchrl_hrl.multiagent_ddpg import make_multiagent_ddpg
        >>> obs = Composite(agent=Composite(observation=Unbounded((2, 1)), shape=(2,)))
        >>> act = Composite(agent=Composite(action=OneHot(3, shape=(2, 3)), shape=(2,)))
        >>> agent = make_igasil(make_multiagent_ddpg(obs, act, group="agent", batch_size=4),
        ...                     max_episode_length=1)
        >>> frames = agent.policy(TensorDict({("agent", "observation"): torch.ones(8, 2, 1)}, [8]))
        >>> frames["next"] = TensorDict({("agent", "observation"): torch.ones(8, 2, 1),
        ...     ("agent", "reward"): torch.ones(8, 2, 1), ("agent", "done"): torch.ones(8, 2, 1).bool(),
        ...     ("agent", "terminated"): torch.ones(8, 2, 1).bool(), "done": torch.ones(8, 1).bool()}, [8])
        >>> agent.extend(frames)
        >>> sorted(agent.update())[:3]
        ['d_good', 'd_replay', 'env_reward']
    """
    if not isinstance(ddpg, MultiAgentDDPG):
        raise TypeError(f"ddpg must be a MultiAgentDDPG, got {type(ddpg).__name__}")
    if ddpg.centralised_critic:
        raise ValueError("IGASIL's learners are independent: build ddpg with centralised_critic=False")
    settings = SelfImitationSettings() if settings is None else settings
    keys = group_keys(ddpg.group)
    n_agents, obs_dim, n_actions = ddpg.n_agents, ddpg.observation_dim, ddpg.num_actions
    buffers = [
        TopKTrajectoryBuffer(
            settings.capacity, max_episode_length, keys=[keys["observation"], keys["action"]],
            reward_key=keys["reward"] if settings.rank_key is None else settings.rank_key,
            agent_index=i, return_decay=1.0 - settings.priority_decay,
            subtrajectory_length=settings.subtrajectory_length, min_return=settings.min_return,
            generator=generator,
        )
        for i in range(n_agents)
    ]
    discriminator = Discriminator(
        obs_dim, n_actions, num_cells=settings.discriminator_cells, activation=torch.nn.ReLU,
        n_agents=n_agents, share_params=False, observation_key=keys["observation"],
        action_key=keys["action"],
    )
    reward = DiscriminatorReward(discriminator, form=settings.reward_form, coef=0.0,
                                 clip=settings.clip, center=settings.center, reward_key=keys["reward"],
                                 out_key=keys["reward"])
    return IGASIL(ddpg=ddpg, buffers=buffers, discriminator=discriminator,
                  optimizer=torch.optim.Adam(discriminator.parameters(),
                                             lr=settings.discriminator_lr),
                  reward=reward, settings=settings, generator=generator)
