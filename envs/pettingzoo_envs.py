"""Multi-agent tasks as TorchRL envs, by name: the matrix games, predator-prey and the mpe2 tasks.

TorchRL 0.14's ``PettingZooEnv(task=...)`` cannot find any task on pettingzoo 1.27 (it trips on
the MPE tasks' move to the ``mpe2`` package), so this builds the PettingZoo parallel env itself
and wraps it with TorchRL's ``PettingZooWrapper``.
"""

from __future__ import annotations

import importlib
import warnings
from collections.abc import Sequence

import torch
from torchrl.envs import EnvBase, PettingZooWrapper

from torchrl_hrl.envs.matrix_game import (
    MATRIX_GAMES,
    BatchedMatrixGameEnv,
    MatrixGameEnv,
    matrix_payoff,
)

__all__ = ["DirectAgentsPettingZooWrapper", "make_pettingzoo_env", "pettingzoo_env_names",
           "wrap_parallel_env"]

#: The name of ``torchrl_hrl.envs.predator_prey``'s task.
PREDATOR_PREY = "predator_prey"


def _mpe2_names() -> list[str]:
    from mpe2.all_modules import mpe_environments

    return sorted(name.split("/", 1)[1] for name in mpe_environments)


def pettingzoo_env_names() -> list[str]:
    """Every name :func:`make_pettingzoo_env` builds.

    Examples:
        >>> names = pettingzoo_env_names()
        >>> names[:3], "simple_spread_v4" in names
        (['climbing', 'penalty', 'predator_prey'], True)
    """
    return [*MATRIX_GAMES, PREDATOR_PREY, *_mpe2_names()]


def _batch_size(batched) -> torch.Size:
    if isinstance(batched, bool):
        raise TypeError(f"batched must be a batch size (a positive int or a sequence of them), "
                        f"got {batched!r}")
    sizes = (batched,) if isinstance(batched, int) else batched
    if not isinstance(sizes, Sequence) or not all(
        isinstance(s, int) and not isinstance(s, bool) and s >= 1 for s in sizes
    ):
        raise TypeError(f"batched must be a batch size (a positive int or a sequence of them), "
                        f"got {batched!r}")
    return torch.Size(sizes)


def _parallel_env(name: str, kwargs: dict):
    """The PettingZoo parallel env ``name`` names, built with ``kwargs``."""
    if name in MATRIX_GAMES:
        payoff = matrix_payoff(name, k=kwargs.pop("k", None))
        return MatrixGameEnv(payoff, name=name, **kwargs)
    if name == PREDATOR_PREY:
        from torchrl_hrl.envs import predator_prey

        return predator_prey.parallel_env(**kwargs)
    if name in _mpe2_names():
        return importlib.import_module(f"mpe2.{name}").parallel_env(**kwargs)
    raise ValueError(f"name must be one of {pettingzoo_env_names()}, got {name!r}")


def make_pettingzoo_env(
    name: str,
    *,
    categorical_actions: bool = False,
    seed: int | None = None,
    batched: int | Sequence[int] | None = None,
    return_state: bool = False,
    **kwargs,
) -> EnvBase:
    """The multi-agent task ``name`` as a TorchRL env.

    ``PettingZooWrapper(<the task's parallel env>, categorical_actions=..., seed=...)``, with the
    wrapper's default grouping (agents named ``"<group>_<i>"`` share the group ``"<group>"``):

    * ``"climbing"``, ``"penalty"``: :class:`~torchrl_hrl.envs.matrix_game.MatrixGameEnv`, group
      ``"agent"``; kwargs ``episode_length`` (default ``1``) and, for the penalty game only,
      ``k``, the miscoordination penalty (default ``-100``);
    * ``"predator_prey"``: ``torchrl_hrl.envs.predator_prey.parallel_env(**kwargs)``;
    * any mpe2 task by its module name (``"simple_spread_v4"``, ``"simple_tag_v4"``, ...):
      ``mpe2.<name>.parallel_env(**kwargs)``.

    Args:
        name (str): one of :func:`pettingzoo_env_names`.

    Keyword Args:
        categorical_actions (bool, optional): discrete actions as indices instead of one-hot.
            Defaults to ``False``.
        seed (int, optional): the wrapper's (or the batched twin's) seed.
        batched (int or sequence of int, optional): for the matrix games only, the batched torch
            twin :class:`~torchrl_hrl.envs.matrix_game.BatchedMatrixGameEnv` with this batch
            size instead of the wrapped PettingZoo env (same keys and specs, one tensor op per
            step for the whole batch).
        return_state (bool, optional): the wrapped env also returns the task's global
            ``"state"`` (``PettingZooWrapper(..., return_state=True)``: what QMIX's mixer and
            centralised critics read). Not for the batched twin. Defaults to ``False``.
        **kwargs: the task's own arguments.

    Examples:
        >>> env = make_pettingzoo_env("penalty", k=-50, episode_length=3)
        >>> env.group_map
        {'agent': ['agent_0', 'agent_1']}
        >>> env.rollout(3)["next", "agent", "reward"].shape
        torch.Size([3, 2, 1])
        >>> twin = make_pettingzoo_env("climbing", batched=4)
        >>> twin.batch_size, twin.full_action_spec["agent", "action"].shape
        (torch.Size([4]), torch.Size([4, 2, 3]))
    """
    if not isinstance(name, str):
        raise TypeError(f"name must be a str, one of {pettingzoo_env_names()}, got {name!r}")
    if batched is not None:
        if name not in MATRIX_GAMES:
            raise ValueError(f"batched is only available for the matrix games {list(MATRIX_GAMES)},"
                             f" got name={name!r}")
        if return_state:
            raise ValueError("return_state is not available with batched (the matrix games "
                             "are stateless)")
        batch_size = _batch_size(batched)
        payoff = matrix_payoff(name, k=kwargs.pop("k", None))
        env = BatchedMatrixGameEnv(payoff, batch_size, categorical_actions=categorical_actions,
                                   **kwargs)
        if seed is not None:
            env.set_seed(seed)
        return env
    return wrap_parallel_env(_parallel_env(name, dict(kwargs)), categorical_actions=categorical_actions,
                             seed=seed, return_state=return_state)


class DirectAgentsPettingZooWrapper(PettingZooWrapper):
    """TorchRL's ``PettingZooWrapper``, reading the PettingZoo env's agent lists directly.

    The wrapper reads ``self.agents`` on every step (and ``possible_agents`` / ``agent_selection``
    elsewhere); it defines none of them, so ``EnvBase.__getattr__`` answers each read only after
    listing the whole module's attributes twice (``dir``) and then forwards it to the wrapped
    env. These properties forward at once: the same values, a tenth of the wrapper's per-step
    cost less (``benchmarks/predator_prey_speed.py``).
    """

    @property
    def agents(self) -> list[str]:
        return self._env.agents

    @property
    def possible_agents(self) -> list[str]:
        return self._env.possible_agents

    @property
    def agent_selection(self) -> str:
        return self._env.agent_selection


def wrap_parallel_env(parallel_env, *, categorical_actions: bool = False, seed: int | None = None,
                      return_state: bool = False) -> PettingZooWrapper:
    """``PettingZooWrapper(parallel_env, ...)`` (as :class:`DirectAgentsPettingZooWrapper`)
    without its version warning.

    TorchRL 0.14 warns on every PettingZoo but 1.24.3; this project pins and tests 1.27.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
        return DirectAgentsPettingZooWrapper(parallel_env, categorical_actions=categorical_actions,
                                             seed=seed, return_state=return_state)
