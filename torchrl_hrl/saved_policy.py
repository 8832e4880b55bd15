"""A trained policy in one self-describing file, and the way back to a TorchRL policy.

``policy.pt`` holds only JSON-able facts and tensors (``torch.load(weights_only=True)`` reads it):
a format version, the name of a registered *builder*, the keyword arguments that rebuild the
acting modules (specs written as type / shape / dtype / bounds), the modules' state dict, the
specs of the env the policy was trained on, and the recipe's name and config. Loading needs no
recipe: the builder calls the library's own ``make_*`` helper, so no architecture is written twice.

    env = policy_env("runs/hiro_point/x/policy.pt", PointNavEnv(batch_size=[4]))
    policy = load_policy("runs/hiro_point/x/policy.pt", env)       # deterministic by default
    rollout = env.rollout(50, policy)

Some policies keep acting state in env transforms, as TorchRL's own hierarchical pieces do: HIRO's
goal is carried by ``GoalTransition`` and refreshed every ``c`` steps from ``StepCounter``'s
count. Such a policy needs those transforms on the env it acts in: :func:`policy_env` adds them
to a bare task env, and :func:`load_policy` refuses an env that lacks an entry the policy reads.
The observation pre-processing a policy was trained behind (``DoubleToFloat``, ``ObservationNorm``
with its statistics) travels the same way: :func:`observation_transforms` writes it down and
:func:`policy_env` puts it back, so a loaded PPO or HAC policy sees the numbers it was trained on.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Binary, Bounded, Categorical, Composite, OneHot, TensorSpec, Unbounded
from torchrl.envs import Compose, DoubleToFloat, EnvBase, ObservationNorm, Transform, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor

__all__ = [
    "FORMAT_VERSION",
    "ActingPolicy",
    "DeterministicPolicy",
    "PolicyExport",
    "cooperative_export",
    "dqn_export",
    "hac_export",
    "hiro_export",
    "hpg_export",
    "load_policy",
    "make_observation_transforms",
    "multiagent_export",
    "policy_env",
    "policy_info",
    "observation_transforms",
    "policy_transforms",
    "ppo_export",
    "register_builder",
    "save_policy",
    "spec_from_dict",
    "spec_to_dict",
]

FORMAT_VERSION = 1
_FORMAT = "torchrl_hrl.policy"


# ---------------------------------------------------------------------------------------------
# specs and keyword arguments as JSON


def spec_to_dict(spec: TensorSpec) -> dict[str, Any]:
    """A TorchRL spec as JSON-able facts (type, shape, dtype, bounds or number of values).

    Examples:
        >>> from torchrl.data import Bounded, Composite
        >>> spec = Composite(action=Bounded(-1.0, 1.0, shape=(2,)))
        >>> spec_to_dict(spec)["entries"]["action"]["high"]
        [1.0, 1.0]
        >>> spec_from_dict(spec_to_dict(spec))["action"] == spec["action"]
        True
    """
    if isinstance(spec, Composite):
        return {"type": "Composite", "shape": list(spec.shape),
                "entries": {k: None if v is None else spec_to_dict(v) for k, v in spec.items()}}
    facts: dict[str, Any] = {"shape": list(spec.shape), "dtype": str(spec.dtype).removeprefix("torch.")}
    # Subclasses first: Binary is a Categorical.
    if isinstance(spec, Binary):
        return {"type": "Binary", **facts}
    if type(spec) is Categorical:
        return {"type": "Categorical", "n": int(spec.space.n), **facts}
    if type(spec) is OneHot:
        return {"type": "OneHot", "n": int(spec.space.n), **facts}
    if isinstance(spec, Bounded):
        return {"type": "Bounded", "low": spec.space.low.tolist(), "high": spec.space.high.tolist(),
                **facts}
    if isinstance(spec, Unbounded):
        return {"type": "Unbounded", **facts}
    raise TypeError(f"spec_to_dict handles Composite, Bounded, Unbounded, Categorical, OneHot and "
                    f"Binary specs, got {type(spec).__name__}")


def spec_from_dict(facts: Mapping[str, Any], device: torch.device | str = "cpu") -> TensorSpec:
    """The spec :func:`spec_to_dict` described, on ``device``."""
    kind, shape = facts["type"], torch.Size(facts["shape"])
    if kind == "Composite":
        entries = {k: None if v is None else spec_from_dict(v, device)
                   for k, v in facts["entries"].items()}
        return Composite(entries, shape=shape, device=device)
    dtype = getattr(torch, facts["dtype"])
    if kind == "Bounded":
        return Bounded(torch.tensor(facts["low"], dtype=dtype), torch.tensor(facts["high"], dtype=dtype),
                       shape=shape, dtype=dtype, device=device)
    if kind == "Unbounded":
        return Unbounded(shape=shape, dtype=dtype, device=device)
    if kind in ("Categorical", "OneHot"):
        cls = Categorical if kind == "Categorical" else OneHot
        return cls(facts["n"], shape=shape, dtype=dtype, device=device)
    if kind == "Binary":
        return Binary(shape=shape, dtype=dtype, device=device)
    raise ValueError(f"unknown spec type {kind!r} in a saved policy")


def _encode(value: Any, where: str) -> Any:
    """JSON-able form of builder arguments: specs and tuples tagged so that they come back."""
    if isinstance(value, TensorSpec):
        return {"__spec__": spec_to_dict(value)}
    if isinstance(value, tuple):
        return {"__tuple__": [_encode(v, f"{where}[{i}]") for i, v in enumerate(value)]}
    if isinstance(value, list):
        return [_encode(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, Mapping):
        bad = [k for k in value if not isinstance(k, str) or k.startswith("__")]
        if bad:
            raise TypeError(f"{where}: keys must be strings not starting with '__', got {bad}")
        return {k: _encode(v, f"{where}[{k!r}]") for k, v in value.items()}
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"{where} must be JSON-able (numbers, strings, lists, tuples, dicts, TorchRL "
                    f"specs), got {type(value).__name__}")


def _decode(value: Any, device: torch.device) -> Any:
    if isinstance(value, list):
        return [_decode(v, device) for v in value]
    if isinstance(value, dict):
        if "__spec__" in value:
            return spec_from_dict(value["__spec__"], device)
        if "__tuple__" in value:
            return tuple(_decode(v, device) for v in value["__tuple__"])
        return {k: _decode(v, device) for k, v in value.items()}
    return value


# ---------------------------------------------------------------------------------------------
# builders


@dataclass
class ActingPolicy:
    """What a builder returns: the acting modules and the env transforms they read.

    Attributes:
        policy: modules with the same parameters (names and shapes) as the trained policy: a
            TorchRL policy, or plain modules that a learner's own loop runs (not stepped in an env).
        transforms: builds the env transforms the policy needs (``None``: a bare task env will do).
    """

    policy: TensorDictModuleBase | torch.nn.Module
    transforms: Callable[[], Transform] | None = None


_BUILDERS: dict[str, Callable[..., ActingPolicy]] = {}


def register_builder(name: str) -> Callable[[Callable[..., ActingPolicy]], Callable[..., ActingPolicy]]:
    """Register ``builder(device=..., **kwargs) -> ActingPolicy`` under ``name`` (a decorator)."""
    if not isinstance(name, str) or not name:
        raise TypeError(f"a builder name must be a non-empty string, got {name!r}")

    def register(builder):
        if name in _BUILDERS:
            raise ValueError(f"a policy builder named {name!r} is already registered")
        _BUILDERS[name] = builder
        return builder

    return register


def _builder(name: str) -> Callable[..., ActingPolicy]:
    if name not in _BUILDERS:
        raise ValueError(f"builder must be one of the registered policy builders {sorted(_BUILDERS)}, "
                         f"got {name!r}")
    return _BUILDERS[name]


@register_builder("hiro")
def _build_hiro(*, observation_spec: Composite, action_spec: Composite, goal: Mapping[str, Any],
                num_cells: tuple[int, ...], device: torch.device, **kwargs) -> ActingPolicy:
    """HIRO's hierarchical policy, from :func:`~torchrl_hrl.hiro.make_hiro`'s own arguments."""
    from torchrl_hrl.hiro import GoalSpace, TD3Settings, make_hiro

    # Only the acting modules are kept: replay and correction are built as small as allowed.
    agent = make_hiro(observation_spec, action_spec, GoalSpace(**goal), correction=False,
                      td3=TD3Settings(num_cells=num_cells, batch_size=1, buffer_size=1),
                      device=device, **kwargs)
    return ActingPolicy(agent.policy, agent.make_transforms)


@register_builder("goal_relabel")
def _build_goal_relabel(*, observation_spec: Composite, action_spec: Composite, method: str,
                        device: torch.device, **kwargs) -> ActingPolicy:
    """The goal-conditioned actor of :func:`~torchrl_hrl.goal_relabel.make_goal_relabel_agent`."""
    from torchrl_hrl.goal_relabel import make_goal_relabel_agent

    agent = make_goal_relabel_agent(observation_spec, action_spec, method, batch_size=1,
                                    buffer_size=1, device=device, **kwargs)
    return ActingPolicy(agent.actor)


@dataclass(frozen=True)
class PolicyExport:
    """What :func:`torchrl_hrl.training.train` saves as ``policy.pt`` with every checkpoint.

    Attributes:
        policy: the acting modules (their state dict is saved).
        builder: the registered builder that rebuilds them (e.g. ``"hiro"``).
        builder_kwargs: its keyword arguments (JSON-able values and TorchRL specs).
        env_info: ``observation_spec`` and ``action_spec`` of the task env (checked on load), and
            any other JSON-able facts about it.
        recipe: the recipe that trained the policy (``recipes/<recipe>.py``), for evaluation.
    """

    policy: torch.nn.Module
    builder: str
    builder_kwargs: Mapping[str, Any]
    env_info: Mapping[str, Any]
    recipe: str | None = None


def _action_key(actor: torch.nn.Module):
    """The key an actor writes its action to (a ProbabilisticActor writes loc and scale first)."""
    keys = list(actor.out_keys)
    return keys[-1] if isinstance(actor, ProbabilisticActor) else keys[0]


def hiro_export(agent, observation_spec: Composite, action_spec: Composite, *,
                low_sigma: float = 1.0, high_sigma: float = 1.0,
                recipe: str | None = None) -> PolicyExport:
    """The export of a :class:`~torchrl_hrl.hiro.HIRO` that ``make_hiro`` built from these specs.

    The goal space, period, keys, hidden sizes and the low level's observation dims are read from
    ``agent``; ``low_sigma`` / ``high_sigma`` are ``make_hiro``'s exploration noise (used when the
    policy is loaded with ``deterministic=False``).
    """
    transforms = agent.make_transforms
    # The network inside the actor, deterministic or a ProbabilisticActor's loc-scale net.
    low_net = next(m for m in agent.low_actor.modules() if hasattr(m, "observation_dims"))
    linears = [m for m in low_net.modules() if isinstance(m, torch.nn.Linear)]
    dims = low_net.observation_dims
    kwargs = dict(observation_spec=observation_spec, action_spec=action_spec,
                  goal={"dims": list(agent.goal_dims), "low": agent.goal_spec.space.low.tolist(),
                        "high": agent.goal_spec.space.high.tolist()},
                  num_cells=tuple(m.out_features for m in linears[:-1]), c=agent.c,
                  high_keys=tuple(agent.high_actor.in_keys),
                  low_observation_dims=None if dims is None else dims.tolist(),
                  low_sigma=low_sigma, high_sigma=high_sigma,
                  intrinsic_scale=transforms.keywords["intrinsic_scale"],
                  observation_key=transforms.keywords["observation_key"],
                  goal_key=transforms.keywords["goal_key"], action_key=_action_key(agent.low_actor),
                  low_actor_kind=agent.low_actor_kind, high_actor_kind=agent.high_actor_kind)
    return PolicyExport(agent.policy, "hiro", kwargs,
                        {"observation_spec": observation_spec, "action_spec": action_spec},
                        recipe=recipe)


# ---------------------------------------------------------------------------------------------
# observation pre-processing


def _env_transforms(env: EnvBase) -> list[Transform]:
    if not isinstance(env, TransformedEnv):
        return []
    return list(env.transform) if isinstance(env.transform, Compose) else [env.transform]


def observation_transforms(env: EnvBase) -> list[dict[str, Any]]:
    """The observation pre-processing of ``env`` as JSON facts, in order: its ``DoubleToFloat``
    and ``ObservationNorm`` transforms (keys, and the normaliser's ``loc`` and ``scale``).

    The other transforms of a training env (delayed or summed rewards, counters) do not change
    what a policy sees; the builders add the acting-state transforms their policy reads.

    Examples:
        >>> import torch
        >>> from torchrl.envs import ObservationNorm, TransformedEnv
        >>> from torchrl_hrl.envs import PointNavEnv
        >>> env = TransformedEnv(PointNavEnv(batch_size=[2]), ObservationNorm(
        ...     loc=0.0, scale=10.0, in_keys=["observation"], standard_normal=True))
        >>> facts = observation_transforms(env)
        >>> facts[0]["type"], facts[0]["scale"]
        ('ObservationNorm', 10.0)
        >>> type(make_observation_transforms(facts)[0]).__name__
        'ObservationNorm'
    """
    facts = []
    for t in _env_transforms(env):
        keys = {"in_keys": list(t.in_keys), "out_keys": list(t.out_keys)}
        if isinstance(t, DoubleToFloat):
            facts.append({"type": "DoubleToFloat", **keys})
        elif isinstance(t, ObservationNorm):
            facts.append({"type": "ObservationNorm", "loc": t.loc.tolist(),
                          "scale": t.scale.tolist(), "standard_normal": bool(t.standard_normal),
                          **keys})
    return facts


def make_observation_transforms(facts: list[Mapping[str, Any]]) -> list[Transform]:
    """The transforms :func:`observation_transforms` wrote down (the statistics exactly)."""
    made = []
    for f in facts:
        keys = {"in_keys": f["in_keys"], "out_keys": f["out_keys"]}
        if f["type"] == "DoubleToFloat":
            made.append(DoubleToFloat(**keys))
        elif f["type"] == "ObservationNorm":
            made.append(ObservationNorm(loc=torch.tensor(f["loc"], dtype=torch.float32),
                                        scale=torch.tensor(f["scale"], dtype=torch.float32),
                                        standard_normal=f["standard_normal"], **keys))
        else:
            raise ValueError(f"unknown observation transform {f['type']!r} in a saved policy")
    return made


def _acting_env_info(env: EnvBase) -> dict[str, Any]:
    """The task env's specs (what :func:`policy_env` takes) and the specs the policy acts on."""
    base = env.base_env if isinstance(env, TransformedEnv) else env
    processed = env.full_observation_spec
    # the task env's own entries as the policy sees them (training transforms add other entries)
    acting = Composite(shape=processed.shape, device=processed.device)
    for key in base.full_observation_spec.keys(True, True):
        acting[key] = processed[key]
    return {"observation_spec": base.full_observation_spec, "action_spec": base.full_action_spec,
            "acting_observation_spec": acting}


def _hidden_sizes(module: torch.nn.Module) -> tuple[int, ...]:
    """The hidden layer sizes of an MLP inside ``module`` (every Linear but the last)."""
    linears = [m for m in module.modules() if isinstance(m, torch.nn.Linear)]
    return tuple(m.out_features for m in linears[:-1])


@register_builder("ppo")
def _build_ppo(*, observation_spec: Composite, action_spec: Composite,
               observation_transforms: list, device: torch.device, **kwargs) -> ActingPolicy:
    """The actor of :func:`~torchrl_hrl.ppo.make_ppo`, behind the observation pre-processing it
    was trained with."""
    from torchrl_hrl.ppo import make_ppo

    ppo = make_ppo(observation_spec, action_spec, device=device, **kwargs)
    facts = list(observation_transforms)
    return ActingPolicy(ppo.actor, lambda: Compose(*make_observation_transforms(facts)))


def ppo_export(actor: torch.nn.Module, env: TransformedEnv, *, num_cells: tuple[int, ...],
               observation_key="observation", action_key="action",
               recipe: str | None = None) -> PolicyExport:
    """The export of a :func:`~torchrl_hrl.ppo.make_ppo` actor trained on ``env``.

    ``env`` is the training env: a task env behind transforms. Its ``DoubleToFloat`` and
    ``ObservationNorm`` (with the statistics at the time of the call) are saved, so
    :func:`policy_env` rebuilds them on a bare task env.
    """
    kwargs = dict(observation_spec=env.observation_spec, action_spec=env.full_action_spec,
                  num_cells=tuple(num_cells), observation_key=observation_key,
                  action_key=action_key, observation_transforms=observation_transforms(env))
    return PolicyExport(actor, "ppo", kwargs, _acting_env_info(env), recipe=recipe)


@register_builder("hac")
def _build_hac(*, observation_spec: Composite, action_spec: Composite,
               observation_transforms: list, device: torch.device, **kwargs) -> ActingPolicy:
    """HAC's policy of :func:`~torchrl_hrl.hac.make_hac`; its transforms are the observation
    pre-processing and the :class:`~torchrl_hrl.hac.HACLevelEpisodes` that carries the levels."""
    from torchrl_hrl.hac import make_hac

    agent = make_hac(observation_spec, action_spec, batch_size=1, buffer_size=1, device=device,
                     **kwargs)
    facts = list(observation_transforms)

    def transforms() -> Compose:
        return Compose(*make_observation_transforms(facts), agent.make_transform())

    return ActingPolicy(agent.policy, transforms)


def hac_export(agent, env: TransformedEnv, *, recipe: str | None = None) -> PolicyExport:
    """The export of a :class:`~torchrl_hrl.hac.HAC` that ``make_hac`` built for ``env``.

    ``env`` is the training env (the task env, its observation pre-processing and the agent's
    transform). The levels' layout is read from ``agent.transform``, the hidden sizes and the
    exploration settings from ``agent.policy``; the action boxes and noise are buffers of the
    policy, saved with its state dict.
    """
    t, policy = agent.transform, agent.policy
    top = policy.num_levels - 1
    # make_hac checks subgoal_low < subgoal_high; with one level there is no subgoal box
    sub_low = policy.get_buffer("low1").tolist() if top > 0 else -1.0
    sub_high = policy.get_buffer("high1").tolist() if top > 0 else 1.0
    kwargs = dict(
        observation_spec=env.observation_spec, action_spec=env.full_action_spec,
        num_levels=t.num_levels, horizon=t.horizon, end_goal_dims=list(t.end_goal_dims),
        subgoal_dims=list(t.subgoal_dims), end_threshold=t.end_threshold.tolist(),
        subgoal_threshold=t.subgoal_threshold.tolist(), subgoal_low=sub_low, subgoal_high=sub_high,
        end_goal=None if t.end_goal is None else t.end_goal.tolist(), end_goal_key=t.end_goal_key,
        observation_key=t.observation_key, action_key=t.action_key, goal_key=t.goal_key,
        state_key=t.state_key, num_cells=_hidden_sizes(policy.actors[0]),
        random_action_prob=policy.random_action_prob, subgoal_test_prob=policy.subgoal_test_prob,
        observation_transforms=observation_transforms(env))
    return PolicyExport(policy, "hac", kwargs, _acting_env_info(env), recipe=recipe)


@register_builder("hdqn")
def _build_hdqn(*, observation_spec: Composite, action_spec: TensorSpec, device: torch.device,
                **kwargs) -> ActingPolicy:
    """h-DQN's meta-controller and controller (:func:`~torchrl_hrl.hdqn.make_hdqn`); their
    transforms are :func:`~torchrl_hrl.hdqn.hdqn_transforms` (episode start, goal reached, the
    option bookkeeping that :class:`~torchrl_hrl.transforms.goal_reached.OptionTracker` keeps)."""
    from torchrl_hrl.hdqn import hdqn_transforms, make_hdqn

    agent = make_hdqn(observation_spec, action_spec, batch_size=1, meta_batch_size=1,
                      buffer_size=1, meta_buffer_size=1, device=device, **kwargs)
    keys = {k: kwargs[k] for k in ("observation_key", "goal_key") if k in kwargs}
    return ActingPolicy(agent.policy, lambda: hdqn_transforms(**keys))


@register_builder("flat_dqn")
def _build_flat_dqn(*, observation_spec: Composite, action_spec: TensorSpec, device: torch.device,
                    **kwargs) -> ActingPolicy:
    """The Q-network and its epsilon-greedy module of :func:`~torchrl_hrl.hdqn.make_flat_dqn`."""
    from torchrl_hrl.hdqn import make_flat_dqn

    agent = make_flat_dqn(observation_spec, action_spec, batch_size=1, buffer_size=1,
                          device=device, **kwargs)
    return ActingPolicy(agent.policy)


def dqn_export(agent, env: TransformedEnv, *, num_cells: tuple[int, ...],
               recipe: str | None = None) -> PolicyExport:
    """The export of an h-DQN (:func:`~torchrl_hrl.hdqn.make_hdqn`) or flat DQN
    (:func:`~torchrl_hrl.hdqn.make_flat_dqn`) agent built from ``env``'s specs with these hidden
    sizes and the default keys but the env's action and reward keys."""
    from torchrl_hrl.hdqn import HDQNAgent

    builder = "hdqn" if isinstance(agent, HDQNAgent) else "flat_dqn"
    kwargs = dict(observation_spec=env.full_observation_spec, action_spec=env.action_spec,
                  num_cells=tuple(num_cells), action_key=env.action_key, reward_key=env.reward_key)
    return PolicyExport(agent.policy, builder, kwargs, _acting_env_info(env), recipe=recipe)



@register_builder("multiagent_ddpg")
def _build_multiagent_ddpg(*, observation_spec: Composite, action_spec: Composite,
                           device: torch.device, **kwargs) -> ActingPolicy:
    """The actors of :func:`~torchrl_hrl.multiagent_ddpg.make_multiagent_ddpg` (IDDPG, MADDPG and
    IGASIL's learners): one-hot samples, the argmax when loaded deterministic."""
    from torchrl_hrl.multiagent_ddpg import make_multiagent_ddpg

    ddpg = make_multiagent_ddpg(observation_spec, action_spec, batch_size=1, buffer_size=1,
                                device=device, **kwargs)
    return ActingPolicy(ddpg.policy)


@register_builder("independent_q")
def _build_independent_q(*, observation_spec: Composite, action_spec: Composite,
                         device: torch.device, **kwargs) -> ActingPolicy:
    """The Q-networks and epsilon-greedy module of :func:`~torchrl_hrl.independent_q.make_independent_q`."""
    from torchrl_hrl.independent_q import make_independent_q

    agent = make_independent_q(observation_spec, action_spec, batch_size=1, buffer_size=1,
                               device=device, **kwargs)
    return ActingPolicy(agent.policy)


def multiagent_export(agent, env: EnvBase, *, num_cells: tuple[int, ...],
                      recipe: str | None = None) -> PolicyExport:
    """The export of a multi-agent learner built from ``env``'s specs: a
    :class:`~torchrl_hrl.multiagent_ddpg.MultiAgentDDPG`, an :class:`~torchrl_hrl.igasil.IGASIL`
    (its DDPG actors) or an :class:`~torchrl_hrl.independent_q.IndependentQ`."""
    from torchrl_hrl.independent_q import IndependentQ

    learner = getattr(agent, "ddpg", agent)
    kwargs = dict(observation_spec=env.full_observation_spec, action_spec=env.full_action_spec,
                  group=learner.group, num_cells=tuple(num_cells))
    if isinstance(learner, IndependentQ):
        return PolicyExport(learner.policy, "independent_q", kwargs, _acting_env_info(env),
                            recipe=recipe)
    kwargs["centralised_critic"] = learner.centralised_critic
    return PolicyExport(learner.policy, "multiagent_ddpg", kwargs, _acting_env_info(env),
                        recipe=recipe)


# ---------------------------------------------------------------------------------------------
# cooperative value decomposition and credit assignment (recipes/qpd_pettingzoo.py)


@register_builder("value_decomposition")
def _build_value_decomposition(*, observation_spec: Composite, action_spec: Composite,
                               device: torch.device, **kwargs) -> ActingPolicy:
    """QMIX's or VDN's acting policy (:func:`~torchrl_hrl.value_decomposition.make_value_decomposition`):
    the group merge, the per-agent Q network, ε-greedy and the split back into the env's groups."""
    from torchrl_hrl.value_decomposition import make_value_decomposition

    agent = make_value_decomposition(observation_spec, action_spec, batch_size=1, buffer_size=1,
                                     device=device, **kwargs)
    return ActingPolicy(agent.policy)


@register_builder("coma")
def _build_coma(*, observation_spec: Composite, action_spec: Composite, device: torch.device,
                **kwargs) -> ActingPolicy:
    """COMA's decentralised actors (:func:`~torchrl_hrl.coma.make_coma`), between the group merge
    and split; the most likely action when loaded deterministic."""
    from torchrl_hrl.coma import make_coma

    return ActingPolicy(make_coma(observation_spec, action_spec, device=device, **kwargs).policy)


@register_builder("qpd")
def _build_qpd(*, observation_spec: Composite, action_spec: Composite, device: torch.device,
               **kwargs) -> ActingPolicy:
    """QPD's window-LSTM agents and ε-greedy (:func:`~torchrl_hrl.qpd.make_qpd`); their transforms
    are :func:`~torchrl_hrl.qpd.observation_window_transforms`, which write the windows they read."""
    from torchrl_hrl.qpd import make_qpd

    agent = make_qpd(observation_spec, action_spec, batch_size=1, buffer_size=1, device=device,
                     **kwargs)
    return ActingPolicy(agent.policy, agent.make_transforms)


@register_builder("independent_q_groups")
def _build_independent_q_groups(*, groups: list, device: torch.device, **kwargs) -> ActingPolicy:
    """One :func:`~torchrl_hrl.independent_q.make_independent_q` learner per agent group, acting
    one group after the other (independent Q-learning on a task with several groups)."""
    from tensordict.nn import TensorDictSequential

    return ActingPolicy(TensorDictSequential(*(
        _build_independent_q(group=g, device=device, **kwargs).policy for g in groups)))


def _multiagent_mlp(module: torch.nn.Module):
    """The (first) TorchRL ``MultiAgentMLP`` inside ``module``."""
    from torchrl.modules import MultiAgentMLP

    return next(m for m in module.modules() if isinstance(m, MultiAgentMLP))


def _mlp_kwargs(module: torch.nn.Module) -> dict[str, Any]:
    mlp = _multiagent_mlp(module)
    return {"share_params": bool(mlp.share_params), "num_cells": tuple(int(c) for c in mlp.num_cells)}


def cooperative_export(agent, env: EnvBase, *, recipe: str | None = None) -> PolicyExport:
    """The export of a cooperative multi-agent learner built from ``env``'s specs.

    ``agent`` is a :class:`~torchrl_hrl.qpd.QPD`, a :class:`~torchrl_hrl.coma.COMA`, a
    :class:`~torchrl_hrl.value_decomposition.ValueDecomposition` (QMIX or VDN) or, for independent
    Q-learning with one learner per group, a mapping ``{group: IndependentQ}``. Groups, windows,
    hidden sizes and parameter sharing are read from ``agent``; ε (and COMA's exploration floor)
    is a buffer of the policy, saved with its state dict: a COMA policy loaded with
    ``deterministic=False`` samples with the floor it had when saved.

    Args:
        agent: the learner (see above).
        env (EnvBase): the task env the learner was built from (e.g.
            :func:`~torchrl_hrl.envs.cooperative.make_cooperative_env`'s), without the learner's
            own transforms: :func:`policy_env` adds QPD's observation windows to such an env.

    Keyword Args:
        recipe (str, optional): the recipe that trains it.

    Raises:
        TypeError: ``agent`` is none of the learners above.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_hrl.envs.cooperative import make_cooperative_env
        >>> from torchrl_hrl.value_decomposition import make_value_decomposition
        >>> env = make_cooperative_env("spread", seed=0)
        >>> vdn = make_value_decomposition(env.full_observation_spec, env.full_action_spec,
        ...                                groups=["agent"], mixer="vdn", num_cells=(8,))
        >>> export = cooperative_export(vdn, env)
        >>> path = save_policy(Path(tempfile.mkdtemp()) / "policy.pt", export.policy,
        ...                    builder=export.builder, builder_kwargs=export.builder_kwargs,
        ...                    env_info=export.env_info)
        >>> load_policy(path, env)(env.reset())["agent", "action"].shape
        torch.Size([3, 5])
    """
    from torchrl_hrl.coma import COMA
    from torchrl_hrl.independent_q import IndependentQ
    from torchrl_hrl.qpd import QPD
    from torchrl_hrl.value_decomposition import ValueDecomposition

    specs = {"observation_spec": env.full_observation_spec, "action_spec": env.full_action_spec}
    env_info = dict(specs)
    if isinstance(agent, QPD):
        lstm = next(m for m in agent.agent_network.modules() if isinstance(m, torch.nn.LSTM))
        kwargs = dict(groups=list(agent.groups), window=agent.window, hidden_size=lstm.hidden_size)
        return PolicyExport(agent.policy, "qpd", {**specs, **kwargs}, env_info, recipe=recipe)
    if isinstance(agent, COMA):
        layout = agent.merge.layout
        mlp = _mlp_kwargs(agent.actor)
        # the critic reads the merged group's observation and action, and the root state
        agent_keys = [(layout.merged, "observation"), (layout.merged, "action")]
        state_key = next(k for k in agent.critic.in_keys if k not in agent_keys)
        kwargs = dict(groups=list(layout.groups), merged_group=layout.merged,
                      state_key=state_key, actor_cells=mlp["num_cells"],
                      share_params=mlp["share_params"], eps_init=agent.eps_end)
        return PolicyExport(agent.policy, "coma", {**specs, **kwargs}, env_info, recipe=recipe)
    if isinstance(agent, ValueDecomposition):
        layout = agent.merge.layout
        mixer = {"mixer": "vdn"} if agent.state_key is None else {"mixer": "qmix",
                                                                   "state_key": agent.state_key}
        kwargs = dict(groups=list(layout.groups), merged_group=layout.merged, **mixer,
                      **_mlp_kwargs(agent.qnet))
        return PolicyExport(agent.policy, "value_decomposition", {**specs, **kwargs}, env_info,
                            recipe=recipe)
    if isinstance(agent, Mapping) and agent and all(
            isinstance(v, IndependentQ) for v in agent.values()):
        from tensordict.nn import TensorDictSequential

        learners = list(agent.values())
        settings = {_mlp_kwargs(lr.greedy_policy)["num_cells"] for lr in learners}
        sharing = {_mlp_kwargs(lr.greedy_policy)["share_params"] for lr in learners}
        if len(settings) != 1 or len(sharing) != 1:
            raise ValueError("the independent learners must share one network layout (num_cells "
                             f"and share_params), got {sorted(settings)} and {sorted(sharing)}")
        kwargs = dict(groups=[lr.group for lr in learners], **_mlp_kwargs(learners[0].greedy_policy))
        policy = TensorDictSequential(*(lr.policy for lr in learners))
        return PolicyExport(policy, "independent_q_groups", {**specs, **kwargs}, env_info,
                            recipe=recipe)
    raise TypeError(f"agent must be a QPD, COMA or ValueDecomposition learner, or a mapping "
                    f"{{group: IndependentQ}}, got {type(agent).__name__}")


def _ship_task(task: Mapping[str, Any]):
    from torchrl_hrl.envs.ship_steering import ShipTask

    return ShipTask(**task)


@register_builder("hpg_flat")
def _build_hpg_flat(*, task: Mapping[str, Any], device: torch.device, **kwargs) -> ActingPolicy:
    """The flat ship-steering learner's Gaussian linear policy
    (:func:`~torchrl_hrl.hpg.make_flat_ship_learner`) and the tile coding it reads."""
    from torchrl_hrl.hpg import make_flat_ship_learner

    learner = make_flat_ship_learner(_ship_task(task), device=device, **kwargs)
    return ActingPolicy(learner.policy, learner.env.transform.clone)


@register_builder("hpg_hierarchical")
def _build_hpg_hierarchical(*, task: Mapping[str, Any], device: torch.device,
                            **kwargs) -> ActingPolicy:
    """The hierarchical ship-steering learner's acting modules
    (:func:`~torchrl_hrl.hpg.make_hierarchical_ship_learner`): ``q``, the top level's
    Q-table over subtask calls, and ``subtasks``, the subtasks' Gaussian linear policies. The
    top level is a semi-MDP over whole subtask calls, not a policy stepped in an env."""
    from torchrl_hrl.hpg import make_hierarchical_ship_learner

    learner = make_hierarchical_ship_learner(_ship_task(task), device=device, **kwargs)
    return ActingPolicy(torch.nn.ModuleDict({"q": learner.q, "subtasks": learner.policies}))


def hpg_export(agent, *, recipe: str | None = None) -> PolicyExport:
    """The export of a ship-steering learner of :mod:`torchrl_hrl.hpg` (flat or hierarchical).

    The task, tilings and the subtasks are read from ``agent``; the settings that only shape
    learning (step sizes, epsilon, batch sizes) are left out. A flat learner loads as a TorchRL
    policy over ``ShipSteeringEnv`` (:func:`policy_env` adds its ``TileCoding``); a hierarchical
    one loads as its ``q`` and ``subtasks`` modules, for
    :class:`~torchrl_hrl.hpg.HierarchicalShipLearner`'s own loop.
    """
    from torchrl_hrl.envs.ship_steering import ShipSteeringEnv
    from torchrl_hrl.hpg import FlatShipLearner

    task = dataclasses.asdict(agent.task)
    if isinstance(agent, FlatShipLearner):
        coder, policy = agent.env.transform.coder, agent.policy
        kwargs = dict(task=task, tiles=tuple(coder.num_tiles), num_tilings=coder.num_tilings,
                      min_std=policy.min_std, learn_std=policy.std.requires_grad)
        env = agent.env.base_env
        specs = {"observation_spec": env.full_observation_spec, "action_spec": env.full_action_spec}
        return PolicyExport(policy, "hpg_flat", kwargs, specs, recipe=recipe)
    low_coder = next(t.coder for t in agent.call_env.transform if hasattr(t, "coder"))
    first = agent.policies[0]
    kwargs = dict(task=task, subtasks=tuple(agent.subtask_names), num_distances=agent.num_distances,
                  max_calls=agent.max_calls, top_tiles=tuple(agent.top_coder.num_tiles),
                  top_tilings=agent.top_coder.num_tilings, low_tiles=tuple(low_coder.num_tiles),
                  low_tilings=low_coder.num_tilings,
                  low_max_steps=agent.call_env.base_env.task.max_steps,
                  min_std=first.min_std, learn_std=first.std.requires_grad)
    env = ShipSteeringEnv(task=agent.task)
    return PolicyExport(torch.nn.ModuleDict({"q": agent.q, "subtasks": agent.policies}),
                        "hpg_hierarchical", kwargs, {"observation_spec": env.full_observation_spec,
                                                     "action_spec": env.full_action_spec},
                        recipe=recipe)


# ---------------------------------------------------------------------------------------------
# the file


def save_policy(path: str | Path, policy: torch.nn.Module, *, builder: str,
                builder_kwargs: Mapping[str, Any], env_info: Mapping[str, Any],
                recipe: str | None = None, config: Mapping[str, Any] | None = None) -> Path:
    """Write ``policy``'s state dict with everything :func:`load_policy` needs to rebuild it.

    The builder is run once on ``builder_kwargs`` and its modules must hold the same parameters
    as ``policy``: a file that cannot be loaded is never written. The write is atomic.

    Args:
        path: the file to write (``<run>/policy.pt`` in a run folder).
        policy: the trained acting modules.

    Keyword Args:
        builder: a registered builder name (e.g. ``"hiro"``).
        builder_kwargs: the builder's keyword arguments (JSON-able values and TorchRL specs).
        env_info: must hold the task env's ``observation_spec`` and ``action_spec`` (Composite);
            other JSON-able facts are kept as they are.
        recipe: the recipe that trained it (``recipes/<recipe>.py``).
        config: the recipe's config (JSON-able), for evaluation.

    Raises:
        ValueError: an unknown builder, missing env specs, or a builder whose modules do not
            match ``policy``'s parameters.
        TypeError: a value that is not JSON-able.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_hrl.envs import PointNavEnv
        >>> from torchrl_hrl.hiro import GoalSpace, TD3Settings, make_hiro
        >>> base = PointNavEnv(batch_size=[2])
        >>> spec = dict(observation_spec=base.full_observation_spec, action_spec=base.full_action_spec)
        >>> agent = make_hiro(*spec.values(), GoalSpace(dims=[0, 1], low=[-5, -5], high=[5, 5]),
        ...                   c=5, td3=TD3Settings(num_cells=(16,)))
        >>> export = hiro_export(agent, *spec.values())
        >>> path = save_policy(Path(tempfile.mkdtemp()) / "policy.pt", agent.policy,
        ...                    builder=export.builder, builder_kwargs=export.builder_kwargs,
        ...                    env_info=export.env_info)
        >>> policy = load_policy(path, policy_env(path, PointNavEnv(batch_size=[3])))
        >>> policy_env(path, PointNavEnv(batch_size=[3])).rollout(4, policy)["action"].shape
        torch.Size([3, 4, 2])
    """
    if not isinstance(policy, torch.nn.Module):
        raise TypeError(f"policy must be a torch.nn.Module, got {type(policy).__name__}")
    build = _builder(builder)
    for name in ("observation_spec", "action_spec"):
        if not isinstance(env_info.get(name), Composite):
            raise ValueError(f"env_info must hold the task env's {name} (a Composite), "
                             f"got {type(env_info.get(name)).__name__}")
    meta = {"builder_kwargs": _encode(dict(builder_kwargs), "builder_kwargs"),
            "env_info": _encode(dict(env_info), "env_info"),
            "recipe": recipe, "config": _encode(dict(config or {}), "config")}
    json.dumps(meta)  # the decoder's promise: only JSON goes into the file
    state = {k: v.detach().cpu() for k, v in policy.state_dict().items()}
    # The check build initialises networks: it must not move the caller's RNG, or saving a
    # policy with a checkpoint would change the rest of a training run.
    with torch.random.fork_rng(devices=[]):
        rebuilt = build(device=torch.device("cpu"),
                        **_decode(meta["builder_kwargs"], torch.device("cpu")))
    _check_same_parameters(rebuilt.policy.state_dict(), state, builder)
    from torchrl_hrl.experiment import save_checkpoint

    path = Path(path)
    save_checkpoint(path, {"format": _FORMAT, "format_version": FORMAT_VERSION, "builder": builder,
                           **meta, "policy": state})
    return path


def _check_same_parameters(expected: Mapping[str, torch.Tensor], got: Mapping[str, torch.Tensor],
                           builder: str) -> None:
    missing, extra = sorted(set(expected) - set(got)), sorted(set(got) - set(expected))
    shapes = [k for k in set(expected) & set(got) if expected[k].shape != got[k].shape]
    if missing or extra or shapes:
        raise ValueError(f"builder {builder!r} with these builder_kwargs does not rebuild the policy: "
                         f"missing {missing[:5]}, unexpected {extra[:5]}, other shapes {sorted(shapes)[:5]}")


def _read(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no saved policy at {path}")
    try:
        data = torch.load(path, weights_only=True)
    except Exception as err:  # torch raises several kinds for a damaged zip or pickle
        raise ValueError(f"{path} cannot be read as a saved policy ({type(err).__name__})") from None
    if not isinstance(data, dict) or data.get("format") != _FORMAT:
        raise ValueError(f"{path} is not a saved torchrl_hrl policy (an older policy.pt holds a state "
                         "dict alone: retrain, or rebuild the recipe's agent to load it)")
    if data["format_version"] > FORMAT_VERSION:
        raise ValueError(f"{path} has format version {data['format_version']}; this torchrl_hrl "
                         f"reads versions up to {FORMAT_VERSION}")
    return data


def policy_info(path: str | Path) -> dict[str, Any]:
    """A saved policy's facts: ``builder``, ``builder_kwargs``, ``env_info``, ``recipe``, ``config``."""
    data = _read(path)
    cpu = torch.device("cpu")
    return {"builder": data["builder"], "format_version": data["format_version"],
            "recipe": data["recipe"], "config": _decode(data["config"], cpu),
            "builder_kwargs": _decode(data["builder_kwargs"], cpu),
            "env_info": _decode(data["env_info"], cpu)}


def _element_facts(spec: TensorSpec, batch_dims: int) -> dict[str, Any]:
    """A leaf spec's facts for one env element (batch dims dropped, bounds of the first element)."""
    facts = spec_to_dict(spec)
    facts["shape"] = facts["shape"][batch_dims:]
    for bound in ("low", "high"):
        if bound in facts:
            facts[bound] = spec.space.low if bound == "low" else spec.space.high
            facts[bound] = facts[bound].reshape(-1, *facts["shape"])[0].tolist()
    return facts


def _check_env_specs(env: EnvBase, env_info: Mapping[str, Any], *, acting: bool = False) -> None:
    """``env``'s specs against the task env's; with ``acting``, against the specs the policy acts
    on (after its observation pre-processing) where the file holds them."""
    for name in ("observation_spec", "action_spec"):
        behind = acting and f"acting_{name}" in env_info
        saved: Composite = env_info[f"acting_{name}" if behind else name]
        hint = " (a policy trained behind observation transforms acts in policy_env(path, env))"
        actual: Composite = getattr(env, f"full_{name}")
        keys = actual.keys(True, True)
        for key in saved.keys(True, True):
            if key not in keys:
                raise ValueError(f"the env's {name} has no {key!r}, which the policy was trained with "
                                 f"(it holds {list(keys)})")
            want = _element_facts(saved[key], saved.ndim)
            got = _element_facts(actual[key], actual.ndim)
            if want != got:
                raise ValueError(f"the env's {name}[{key!r}] differs from the one the policy was trained "
                                 f"with: saved {want}, env {got}{hint if behind else ''}")


def _needed_keys(policy: TensorDictModuleBase, env: EnvBase) -> list:
    available = set(env.full_observation_spec.keys(True, True)) | set(env.full_state_spec.keys(True, True))
    available |= set(env.full_done_spec.keys(True, True))
    return [k for k in policy.in_keys if k not in available]


def _build(data: Mapping[str, Any], device: torch.device) -> ActingPolicy:
    acting = _builder(data["builder"])(device=device, **_decode(data["builder_kwargs"], device))
    acting.policy.load_state_dict(data["policy"])
    return acting


def policy_transforms(path: str | Path) -> Transform | None:
    """A fresh copy of the env transforms the saved policy reads (HIRO: StepCounter,
    GoalTransition, IntrinsicReward), or ``None`` for a policy that needs none."""
    data = _read(path)
    cpu = torch.device("cpu")
    acting = _builder(data["builder"])(device=cpu, **_decode(data["builder_kwargs"], cpu))
    return None if acting.transforms is None else acting.transforms()


def policy_env(path: str | Path, env: EnvBase) -> EnvBase:
    """``env`` with the transforms the saved policy reads (see :func:`policy_transforms`);
    ``env`` itself for a policy that needs none.

    ``env`` is the bare task env (the same observation and action specs as in training; its
    batch size may differ).

    Raises:
        ValueError: ``env``'s specs differ from the saved ones (the message names the key).
    """
    _check_env_specs(env, _decode(_read(path)["env_info"], torch.device("cpu")))
    transforms = policy_transforms(path)
    # a task env that is itself behind transforms gets one flat Compose (TorchRL's default, said
    # out loud to keep its warning quiet)
    return env if transforms is None else TransformedEnv(env, transforms, auto_unwrap=True)


class DeterministicPolicy(TensorDictModuleBase):
    """Runs ``module`` under one exploration type, whatever the caller's.

    A policy that explores by default (TorchRL's default exploration type is ``RANDOM``) acts
    greedily inside this wrapper, in ``env.rollout`` and collectors alike.

    Args:
        module (TensorDictModuleBase): the policy.

    Keyword Args:
        exploration_type (ExplorationType): defaults to ``ExplorationType.DETERMINISTIC``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule, TensorDictSequential
        >>> from torchrl.data import Bounded
        >>> from torchrl.modules import AdditiveGaussianModule
        >>> spec = Bounded(-1.0, 1.0, shape=(2,))
        >>> noisy = TensorDictSequential(
        ...     TensorDictModule(torch.tanh, in_keys=["observation"], out_keys=["action"]),
        ...     AdditiveGaussianModule(spec=spec, sigma_init=1.0, sigma_end=1.0))
        >>> td = TensorDict(observation=torch.zeros(3, 2), batch_size=[3])
        >>> DeterministicPolicy(noisy)(td)["action"].abs().max().item()
        0.0
    """

    def __init__(self, module: TensorDictModuleBase, *,
                 exploration_type: ExplorationType = ExplorationType.DETERMINISTIC):
        super().__init__()
        self.module = module
        self.exploration_type = exploration_type
        self.in_keys = list(module.in_keys)
        self.out_keys = list(module.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with set_exploration_type(self.exploration_type):
            return self.module(tensordict)


def load_policy(path: str | Path, env: EnvBase | None = None, device: torch.device | str = "cpu",
                *, deterministic: bool = True) -> TensorDictModuleBase | torch.nn.Module:
    """The saved policy as a TorchRL policy that acts on ``env``'s tensordicts.

    Args:
        path: a ``policy.pt`` written by :func:`save_policy` (every recipe writes one in its run
            folder).
        env (EnvBase, optional): the env it will act in; its specs are checked against the saved
            ones, and it must hold every entry the policy reads. A policy that keeps acting state
            in env transforms (HIRO, HAC) or was trained behind observation pre-processing (PPO)
            needs the env :func:`policy_env` returns (or the recipe's own env).
        device: where the modules live.

    Keyword Args:
        deterministic (bool): act greedily whatever the caller's exploration type (default); with
            ``False`` the policy explores as in training unless the caller turns exploration off.

    Returns:
        a TorchRL policy; for a learner that is not stepped in an env (the hierarchical ship
        steering learner) its acting modules, in eval mode.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: a file that is not a saved policy, an env whose specs differ (the message
            names the key), an env that lacks an entry the policy reads, or an env for a policy
            that is not stepped in one.
    """
    device = torch.device(device)
    data = _read(path)
    if env is not None:
        _check_env_specs(env, _decode(data["env_info"], torch.device("cpu")), acting=True)
    policy = _build(data, device).policy.eval()
    if not isinstance(policy, TensorDictModuleBase):
        if env is not None:
            raise ValueError(f"the {data['builder']!r} policy does not act step by step in an env "
                             "(it holds the modules its learner's own loop runs): load it with "
                             "env=None")
        return policy
    if env is not None:
        missing = _needed_keys(policy, env)
        if missing:
            raise ValueError(f"the env holds no {missing}, which the policy reads: act in "
                             f"policy_env(path, env), which adds the transforms that write them")
    return DeterministicPolicy(policy) if deterministic else policy
