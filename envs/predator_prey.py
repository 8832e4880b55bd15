"""Predator-prey: the climbing game stretched over time on MPE physics, as an mpe2 scenario.

The predator-prey task of IGASIL (Hao et al., "Independent Generative Adversarial Self-Imitation
Learning in Cooperative Multiagent Systems", AAMAS 2019, https://arxiv.org/abs/1909.11468), written
on mpe2's own ``World`` / ``Agent`` classes and ``SimpleEnv``, the way mpe2's ``simple_tag``
builds ``raw_env``, ``env`` and ``parallel_env``.

Rules:

* Two learning predators, the PettingZoo agents ``"predator_0"`` and ``"predator_1"`` (TorchRL's
  ``PettingZooWrapper`` groups them as ``"predator"``), move with mpe2's 5-way discrete actions
  (no-op, -x, +x, -y, +y; continuous with ``continuous_actions=True``) inside the walled square
  ``[-1, 1]^2``: a position is clipped to it and the velocity across the wall is dropped. Bodies
  do not collide (a partner must be able to reach a prey its holder sits on).
* Three scripted prey ``a``, ``b``, ``c`` (not PettingZoo agents) rest until a free predator
  comes closer than ``FLEE_RADIUS`` (0.4); then they accelerate away from the nearest free
  predator, plus a push back from the walls that grows over the last ``0.3`` before them (so a
  prey faster than the predators slips out of a corner), at their own acceleration up to their
  own top speed (``PREY_SPEC``).
* Capture: a free predator that touches a prey (centre distance below the sum of the radii), free
  or held by its partner, holds it (the nearest one if it touches several; one prey at a time).
  While a hold lasts, the holder and its prey stand still and the holder's actions do nothing.
* When both predators hold prey at once (the same prey or two different ones), both are paid the
  team payoff ``CLIMBING[prey of predator_0][prey of predator_1]``, the climbing game
  ``[[11, -30, 0], [-30, 7, 6], [0, 0, 5]]`` (rows and columns: prey a, b, c); both holds end and
  the held prey respawn at random free places. Every other step pays ``0``.
* Optional distance shaping (``distance_shaping=w``, off by default), mpe2 ``simple_tag``'s
  adversary shaping: every step both predators also get ``-w`` times the sum over predators of
  the distance to the nearest prey (held ones included, so a free partner is drawn to a hold).
  Random predators never make a joint capture in 40 episodes, so without it learners see no
  reward at all; the capture payoff alone stays in the infos (``"capture_payoff"``).
* A hold lasts ``hold_steps`` (8) steps, the grab's step included: if the partner has not joined
  by then, it ends with payoff ``0`` and the prey respawns.
* Episodes last ``max_cycles`` (60) steps and are truncated, never terminated. Predators and
  prey start uniformly in the square, no prey touching a predator.

Observation of a predator (19 floats): its velocity (2) and position (2); the other predator's
position relative to it (2); each prey's position relative to it (3 x 2) and whether it is held
(3); the prey it holds, one-hot (3, zeros when free), and the steps it has held it over
``hold_steps`` (1).

Captures are reported in each predator's PettingZoo ``info``, which ``PettingZooWrapper`` copies
to ``(group, "info", key)`` (floats): ``"joint_capture"`` (1 on a step that paid a capture cell),
``"capture_payoff"`` (that payoff, else 0) and ``"captures"``, the ``3 x 3`` counts of paid cells
since reset (rows: predator_0's prey). The share of captures worth 11 in an episode is
``captures[0, 0] / captures.sum()`` at its last step. The unwrapped env's ``captures`` gives the
same table.

Deviations from the source:

1. The prey are scripted fleers; the source's were pre-trained DDPG agents.
2. The prey's speeds, their flight rule and sizes are ours (``PREY_SPEC``); predators have
   simple_tag's adversary settings (radius 0.075, acceleration 3, top speed 1). All prey have
   radius 0.05. Prey a outruns the predators (top speed 1.2), so a lone predator catches it
   only by cornering it, and a pair must cut it off, the partner close enough to join the hold
   in time; b runs as fast as a predator (1.0); c is slower (0.8), an easy lone catch. So the
   cells a team reaches without coordinating pay less than herding a together, as in the
   matrix game.
3. What a hold freezes, how long the partner may take and where prey respawn are not given in
   the source; the choices above are ours.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from gymnasium.utils import EzPickle
from mpe2._mpe_utils.core import Agent, World
from mpe2._mpe_utils.scenario import BaseScenario
from mpe2._mpe_utils.simple_env import SimpleEnv, make_env
from pettingzoo.utils.conversions import parallel_wrapper_fn

from torchrl_hrl._checks import check_positive_int

__all__ = [
    "CLIMBING",
    "PREY_NAMES",
    "PREY_SPEC",
    "PredatorPreyWorld",
    "Scenario",
    "env",
    "parallel_env",
    "plot_episode",
    "raw_env",
]

#: The climbing game: the team payoff when predator_0 holds prey ``i`` and predator_1 prey ``j``.
CLIMBING = np.array([[11.0, -30.0, 0.0], [-30.0, 7.0, 6.0], [0.0, 0.0, 5.0]])
PREY_NAMES = ("a", "b", "c")


class PreySpec(NamedTuple):
    """One prey's body: radius, acceleration (mpe2's action sensitivity) and top speed."""

    size: float
    accel: float
    max_speed: float


#: Prey a outruns the predators, b matches them, c is slower; the same size (accelerations
#: 3 x top speed, so each reaches its top speed within a few steps).
PREY_SPEC = (
    PreySpec(size=0.05, accel=3.6, max_speed=1.2),
    PreySpec(size=0.05, accel=3.0, max_speed=1.0),
    PreySpec(size=0.05, accel=2.4, max_speed=0.8),
)
PREDATOR_SIZE = 0.075
PREDATOR_ACCEL = 3.0
PREDATOR_MAX_SPEED = 1.0
ARENA = 1.0  # the walls stand at +-ARENA on both axes
WALL_MARGIN = 0.3  # prey feel the walls this close to them
FLEE_RADIUS = 0.4  # prey flee from a free predator this close to them, else rest
NUM_PREDATORS = 2


class PredatorPreyWorld(World):
    """An mpe2 ``World`` whose ``step`` also moves the prey and applies the capture rules.

    ``agents`` are the two predators (mpe2's ``SimpleEnv`` makes every agent a PettingZoo agent),
    ``prey`` the three scripted prey; ``entities`` lists both, so mpe2's collision, integration
    and drawing see the prey too.

    Args:
        hold_steps (int): steps a lone hold lasts, the grab's step included.

    Attributes:
        held (np.ndarray): per predator, the index of the prey it holds, ``-1`` when free.
        hold_age (np.ndarray): per predator, the steps its hold has lasted.
        captures (np.ndarray): ``3 x 3`` counts of paid cells since reset.
        payoff (float): the team payoff of the last step.
        joint_capture (bool): whether the last step paid a cell.
    """

    def __init__(self, hold_steps: int) -> None:
        super().__init__()
        self.hold_steps = check_positive_int(hold_steps, "hold_steps")
        self.prey: list[Agent] = []
        self.np_random = np.random.default_rng()
        self.held = np.full(NUM_PREDATORS, -1)
        self.hold_age = np.zeros(NUM_PREDATORS, dtype=np.int64)
        self.captures = np.zeros((len(PREY_NAMES), len(PREY_NAMES)), dtype=np.int64)
        self.payoff = 0.0
        self.joint_capture = False

    @property
    def entities(self) -> list[Any]:
        return self.agents + self.prey + self.landmarks

    def reset_game(self, np_random: np.random.Generator) -> None:
        """Place predators and prey at random, no prey touching a predator; clear all holds."""
        self.np_random = np_random
        for agent in self.agents + self.prey:
            agent.state.p_vel = np.zeros(self.dim_p)
            agent.state.c = np.zeros(self.dim_c)
        for predator in self.agents:
            predator.state.p_pos = np_random.uniform(-ARENA, ARENA, self.dim_p)
        self.respawn(np.arange(len(self.prey)))
        self.held[:] = -1
        self.hold_age[:] = 0
        self.captures[:] = 0
        self.payoff = 0.0
        self.joint_capture = False

    def predator_positions(self) -> np.ndarray:
        return np.stack([predator.state.p_pos for predator in self.agents])

    def prey_positions(self) -> np.ndarray:
        return np.stack([prey.state.p_pos for prey in self.prey])

    def prey_held(self) -> np.ndarray:
        """A boolean per prey: held by some predator."""
        return (np.arange(len(self.prey))[:, None] == self.held[None, :]).any(axis=1)

    def respawn(self, prey_indices: np.ndarray) -> None:
        """Put these prey at uniform random places that touch no predator, at rest."""
        for index in np.unique(prey_indices):
            prey = self.prey[index]
            radius = PREDATOR_SIZE + prey.size
            while True:
                pos = self.np_random.uniform(-ARENA, ARENA, self.dim_p)
                gaps = np.linalg.norm(self.predator_positions() - pos, axis=-1)
                if (gaps >= radius).all():
                    break
            prey.state.p_pos = pos
            prey.state.p_vel = np.zeros(self.dim_p)

    def set_prey_actions(self) -> None:
        """Free prey accelerate away from the nearest free predator and off the walls."""
        prey_pos = self.prey_positions()
        free_predators = self.held < 0
        away = prey_pos[:, None] - self.predator_positions()[None]  # [prey, predator, xy]
        dist = np.linalg.norm(away, axis=-1)
        dist = np.where(free_predators[None], dist, np.inf)
        nearest = dist.argmin(axis=1)
        rows = np.arange(len(self.prey))
        flee = away[rows, nearest] / np.maximum(dist[rows, nearest], 1e-9)[:, None]
        alarmed = dist[rows, nearest] < FLEE_RADIUS  # False when no predator is free (inf)
        flee = np.where(alarmed[:, None], flee, 0.0)
        depth = np.clip((np.abs(prey_pos) - (ARENA - WALL_MARGIN)) / WALL_MARGIN, 0.0, 1.0)
        direction = flee - np.sign(prey_pos) * depth
        norm = np.linalg.norm(direction, axis=-1, keepdims=True)
        direction = np.where(norm > 1e-9, direction / np.maximum(norm, 1e-9), 0.0)
        accel = np.array([prey.accel for prey in self.prey])
        force = direction * (accel * alarmed)[:, None]  # held prey: frozen in resolve_captures
        for prey, u in zip(self.prey, force, strict=True):
            prey.action.u = u

    def step(self) -> None:
        """Move the prey, run mpe2's physics (frozen holds, walls), then the capture rules."""
        self.set_prey_actions()
        p_force = self.apply_action_force([None] * len(self.entities))
        for index, prey in enumerate(self.prey, start=len(self.agents)):
            p_force[index] = prey.action.u
        p_force = self.apply_environment_force(p_force)
        self.integrate_state(p_force)
        for agent in self.agents:
            self.update_agent_state(agent)
        self.resolve_captures()

    def integrate_state(self, p_force: list[Any]) -> None:
        """mpe2's integration, then the walls: clip positions, drop velocity across a wall."""
        super().integrate_state(p_force)
        for entity in self.agents + self.prey:
            outside = np.abs(entity.state.p_pos) > ARENA
            entity.state.p_pos = np.clip(entity.state.p_pos, -ARENA, ARENA)
            entity.state.p_vel = np.where(outside, 0.0, entity.state.p_vel)

    def freeze_holds(self) -> None:
        """Stop holders and held prey: mpe2 moves a body by its velocity before updating it."""
        holding = self.held >= 0
        for entity in [self.agents[k] for k in np.flatnonzero(holding)] + [
            self.prey[i] for i in self.held[holding]
        ]:
            entity.state.p_vel = np.zeros(self.dim_p)

    def resolve_captures(self) -> None:
        """Grab touched prey, pay and end joint holds, end lone holds that ran out."""
        self.payoff = 0.0
        self.joint_capture = False
        gaps = self.prey_positions()[None] - self.predator_positions()[:, None]
        dist = np.linalg.norm(gaps, axis=-1)  # [predator, prey]
        radii = PREDATOR_SIZE + np.array([prey.size for prey in self.prey])
        reachable = (dist < radii[None]) & (self.held < 0)[:, None]
        dist = np.where(reachable, dist, np.inf)
        grabs = np.isfinite(dist.min(axis=1))
        self.held = np.where(grabs, dist.argmin(axis=1), self.held)
        self.hold_age = np.where(grabs, 0, self.hold_age)
        self.freeze_holds()
        holding = self.held >= 0
        if holding.all():
            self.payoff = float(CLIMBING[self.held[0], self.held[1]])
            self.joint_capture = True
            self.captures[self.held[0], self.held[1]] += 1
            ended = holding
        else:
            self.hold_age = self.hold_age + holding
            ended = holding & (self.hold_age >= self.hold_steps)
        released = self.held[ended]
        self.held = np.where(ended, -1, self.held)
        self.hold_age = np.where(ended, 0, self.hold_age)
        self.respawn(released)


class Scenario(BaseScenario):
    """Builds the predator-prey world, resets it and reads rewards and observations off it."""

    def __init__(self, distance_shaping: float = 0.0) -> None:
        if distance_shaping < 0:
            raise ValueError(f"distance_shaping must be >= 0, got {distance_shaping!r}")
        self.distance_shaping = float(distance_shaping)

    def make_world(self, hold_steps: int = 8) -> PredatorPreyWorld:
        world = PredatorPreyWorld(hold_steps)
        world.agents = [Agent() for _ in range(NUM_PREDATORS)]
        for k, predator in enumerate(world.agents):
            predator.name = f"predator_{k}"
            predator.silent = True
            predator.collide = False  # a partner must be able to reach a held prey
            predator.size = PREDATOR_SIZE
            predator.accel = PREDATOR_ACCEL
            predator.max_speed = PREDATOR_MAX_SPEED
            predator.color = np.array([0.85, 0.35, 0.35])
        world.prey = [Agent() for _ in PREY_NAMES]
        shades = (0.3, 0.55, 0.8)
        for prey, name, spec, shade in zip(world.prey, PREY_NAMES, PREY_SPEC, shades, strict=True):
            prey.name = name
            prey.silent = True
            prey.collide = False
            prey.size = spec.size
            prey.accel = spec.accel
            prey.max_speed = spec.max_speed
            prey.color = np.array([shade, 0.85, shade])
        return world

    def reset_world(self, world: PredatorPreyWorld, np_random: np.random.Generator) -> None:
        world.reset_game(np_random)

    def reward(self, agent: Agent, world: PredatorPreyWorld) -> float:
        if not self.distance_shaping:
            return world.payoff
        gaps = world.prey_positions()[None] - world.predator_positions()[:, None]
        nearest = np.linalg.norm(gaps, axis=-1).min(axis=1)  # per predator
        return world.payoff - self.distance_shaping * float(nearest.sum())

    def observation(self, agent: Agent, world: PredatorPreyWorld) -> np.ndarray:
        k = world.agents.index(agent)
        pos = agent.state.p_pos
        hold = np.zeros(len(PREY_NAMES))
        if world.held[k] >= 0:
            hold[world.held[k]] = 1.0
        return np.concatenate([
            agent.state.p_vel,
            pos,
            world.agents[1 - k].state.p_pos - pos,
            (world.prey_positions() - pos).ravel(),
            world.prey_held().astype(np.float64),
            hold,
            [world.hold_age[k] / world.hold_steps],
        ])


class raw_env(SimpleEnv, EzPickle):
    """The predator-prey AEC env (wrap it with ``env`` / ``parallel_env`` as mpe2 does).

    Keyword Args:
        max_cycles (int, optional): steps per episode. Defaults to ``60``.
        hold_steps (int, optional): steps a lone hold lasts. Defaults to ``8``.
        distance_shaping (float, optional): weight of the shared distance penalty (mpe2
            ``simple_tag``'s shaping uses ``0.1``). Defaults to ``0.0`` (capture payoffs only).
        continuous_actions (bool, optional): mpe2's continuous movement instead of the 5-way
            discrete one. Defaults to ``False``.
        render_mode (str, optional): ``None``, ``"human"`` or ``"rgb_array"``.
        dynamic_rescaling (bool, optional): mpe2's zoom with the entities' spread.
            Defaults to ``True``.

    Examples:
        >>> from torchrl.envs.libs.pettingzoo import PettingZooWrapper
        >>> env = PettingZooWrapper(parallel_env(), categorical_actions=False, seed=0)
        >>> td = env.rollout(60)
        >>> td["next", "predator", "reward"].shape, td["next", "predator", "info", "captures"].shape
        (torch.Size([60, 2, 1]), torch.Size([60, 2, 3, 3]))
    """

    metadata = {**SimpleEnv.metadata, "name": "predator_prey_v0"}

    def __init__(
        self,
        max_cycles: int = 60,
        hold_steps: int = 8,
        continuous_actions: bool = False,
        render_mode: str | None = None,
        dynamic_rescaling: bool = True,
        distance_shaping: float = 0.0,
    ) -> None:
        check_positive_int(max_cycles, "max_cycles")
        check_positive_int(hold_steps, "hold_steps")
        for name, flag in (("continuous_actions", continuous_actions),
                           ("dynamic_rescaling", dynamic_rescaling)):
            if not isinstance(flag, bool):
                raise TypeError(f"{name} must be a bool, got {flag!r}")
        if render_mode not in (None, *SimpleEnv.metadata["render_modes"]):
            raise ValueError(
                f"render_mode must be None, 'human' or 'rgb_array', got {render_mode!r}"
            )
        EzPickle.__init__(
            self,
            max_cycles=max_cycles,
            hold_steps=hold_steps,
            continuous_actions=continuous_actions,
            render_mode=render_mode,
            dynamic_rescaling=dynamic_rescaling,
            distance_shaping=distance_shaping,
        )
        scenario = Scenario(distance_shaping)
        SimpleEnv.__init__(
            self,
            scenario=scenario,
            world=scenario.make_world(hold_steps),
            max_cycles=max_cycles,
            continuous_actions=continuous_actions,
            render_mode=render_mode,
            dynamic_rescaling=dynamic_rescaling,
        )

    @property
    def captures(self) -> np.ndarray:
        """The ``3 x 3`` counts of paid cells since reset (rows: predator_0's prey)."""
        return self.world.captures.copy()

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> None:
        super().reset(seed=seed, options=options)
        self.report_captures()

    def step(self, action: Any) -> None:
        super().step(action)
        self.report_captures()

    def report_captures(self) -> None:
        """Write the last step's capture into every live agent's ``info``."""
        world = self.world
        for name in self.agents:
            self.infos[name] = {
                "joint_capture": float(world.joint_capture),
                "capture_payoff": world.payoff,
                "captures": world.captures.astype(np.float32),
            }


env = make_env(raw_env)
parallel_env = parallel_wrapper_fn(env)

#: Where a predator's observation (``Scenario.observation``) keeps what a picture needs.
OBS_POSITION = slice(2, 4)
OBS_PREY = slice(6, 12)
OBS_PREY_HELD = slice(12, 15)


def plot_episode(path, observations, *, payoff: float | None = None, title: str | None = None) -> None:
    """Top-down PNG of predator-prey: the walled square, both predators' paths so far and where
    they are, and the prey where predator 0 sees them now (filled while held).

    Args:
        path: the PNG to write.
        observations: the predators' observations up to now, ``[t + 1, 2, 19]`` (the
            ``("predator", "observation")`` of a rollout, the reset one first).

    Keyword Args:
        payoff (float, optional): the capture payoffs earned so far, shown in the title.
        title (str, optional): the title's start (defaults to the step).
    """
    from torchrl_hrl.plotting import _pyplot

    obs = np.asarray(observations, dtype=np.float64)
    if obs.ndim != 3 or obs.shape[1:] != (NUM_PREDATORS, 19):
        raise ValueError(f"observations must be [t + 1, {NUM_PREDATORS}, 19], got {obs.shape}")
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.add_patch(plt.Rectangle((-ARENA, -ARENA), 2 * ARENA, 2 * ARENA, fill=False, lw=2, color="0.3"))
    for k, color in enumerate(("tab:red", "tab:orange")):
        path_k = obs[:, k, OBS_POSITION]
        ax.plot(path_k[:, 0], path_k[:, 1], color=color, lw=1, alpha=0.6)
        ax.add_patch(plt.Circle(path_k[-1], PREDATOR_SIZE, color=color, label=f"predator {k}"))
    now = obs[-1, 0]
    prey = now[OBS_PREY].reshape(len(PREY_NAMES), 2) + now[OBS_POSITION]
    for i, (name, spec, color) in enumerate(zip(PREY_NAMES, PREY_SPEC, ("tab:blue", "tab:green", "tab:purple"),
                                                strict=True)):
        held = now[OBS_PREY_HELD][i] > 0.5
        ax.add_patch(plt.Circle(prey[i], spec.size, color=color, fill=bool(held), lw=1.5,
                                label=f"prey {name}" + (" (held)" if held else "")))
        ax.annotate(name, prey[i], xytext=(4, 4), textcoords="offset points", fontsize=8)
    head = title if title is not None else f"step {obs.shape[0] - 1}"
    ax.set_title(head + ("" if payoff is None else f", payoffs so far {payoff:g}"))
    ax.set_xlim(-1.1 * ARENA, 1.1 * ARENA)
    ax.set_ylim(-1.1 * ARENA, 1.1 * ARENA)
    ax.set_aspect("equal")
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
