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
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Binary, Bounded, Categorical, Composite, OneHot, TensorSpec, Unbounded
from torchrl.envs import EnvBase, Transform, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor

__all__ = [
    "FORMAT_VERSION",
    "ActingPolicy",
    "DeterministicPolicy",
    "PolicyExport",
    "hiro_export",
    "load_policy",
    "policy_env",
    "policy_info",
    "policy_transforms",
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
        policy: modules with the same parameters (names and shapes) as the trained policy.
        transforms: builds the env transforms the policy needs (``None``: a bare task env will do).
    """

    policy: TensorDictModuleBase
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


def _check_env_specs(env: EnvBase, env_info: Mapping[str, Any]) -> None:
    for name in ("observation_spec", "action_spec"):
        saved: Composite = env_info[name]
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
                                 f"with: saved {want}, env {got}")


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
    return env if transforms is None else TransformedEnv(env, transforms)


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
                *, deterministic: bool = True) -> TensorDictModuleBase:
    """The saved policy as a TorchRL policy that acts on ``env``'s tensordicts.

    Args:
        path: a ``policy.pt`` written by :func:`save_policy` (every recipe writes one in its run
            folder).
        env (EnvBase, optional): the env it will act in; its specs are checked against the saved
            ones, and it must hold every entry the policy reads. A policy that keeps acting state
            in env transforms (HIRO) needs the env :func:`policy_env` returns.
        device: where the modules live.

    Keyword Args:
        deterministic (bool): act greedily whatever the caller's exploration type (default); with
            ``False`` the policy explores as in training unless the caller turns exploration off.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: a file that is not a saved policy, an env whose specs differ (the message
            names the key), or an env that lacks an entry the policy reads.
    """
    device = torch.device(device)
    data = _read(path)
    if env is not None:
        _check_env_specs(env, _decode(data["env_info"], torch.device("cpu")))
    policy = _build(data, device).policy.eval()
    if env is not None:
        missing = _needed_keys(policy, env)
        if missing:
            raise ValueError(f"the env holds no {missing}, which the policy reads: act in "
                             f"policy_env(path, env), which adds the transforms that write them")
    return DeterministicPolicy(policy) if deterministic else policy
