"""Evaluate the policy a recipe saved in its run folder, and watch it.

    python recipes/evaluate.py runs/hiro_point/20250101-120000                 # prints, writes evaluation.json
    python recipes/evaluate.py RUN_DIR --episodes 50 --seed 1
    python recipes/evaluate.py RUN_DIR --video rollout.gif                     # or .mp4 (needs imageio-ffmpeg)
    python recipes/evaluate.py RUN_DIR --video rollout.gif --video-every 5     # a frame every 5 steps

Reads RUN_DIR/config.json and RUN_DIR/policy.pt, loads the policy with
``torchrl_hrl.saved_policy.load_policy`` (no replay buffers, no optimisers), rebuilds the recipe's
evaluation env and runs the recipe's own deterministic evaluation: the ``eval/`` metrics have the
names (and, with the run's seed, the values) of its metrics.csv. Writes RUN_DIR/evaluation.json.

``--video`` draws the evaluation episode top-down, one frame per env step: the path so far, the
subgoals the high level has set so far (absolute positions ``s_t + g_t``), the target and the
arena (walls, and for the Ant tasks the chasm, movable blocks or apples); HAC's point task the
same way (the subgoals are the level above's goals); predator-prey's predators, their paths and
the prey (filled while held), with the capture payoffs so far. For the MuJoCo tasks of gasil_mujoco the
frames are MuJoCo's own rendering (headless through EGL). The other recipes have no picture:
``--video`` is refused in one line.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib.util
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType, SimpleNamespace
from typing import Any

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp
from tqdm import tqdm

from torchrl_hrl.experiment import write_json
from torchrl_hrl.saved_policy import load_policy, policy_env, policy_info, policy_transforms

RECIPES_DIR = Path(__file__).resolve().parent


@dataclass
class Evaluation:
    """One recipe's evaluation of a loaded policy.

    Attributes:
        metrics: the recipe's ``eval/`` metrics.
        episode: one deterministic episode ``[T]`` (for the video), or ``None``; or a function
            that makes it, when the evaluation itself does not keep one (then it runs only for a
            video).
        draw: ``draw(png_path, episode, t)`` draws the episode's first ``t`` steps top-down.
        frames: ``frames(every)``: the env's own rendering of an evaluation episode instead,
            ``[N, H, W, 3]`` uint8 at steps 0, ``every``, 2 ``every``, ...
    """

    metrics: dict[str, float]
    episode: Any | Callable[[], Any] = None
    draw: Callable[[Path, Any, int], None] | None = None
    frames: Callable[[int], Any] | None = None


def import_recipe(name: str) -> ModuleType:
    """``recipes/<name>.py`` as a module (evaluate.py is itself a recipe)."""
    path = RECIPES_DIR / f"{name}.py"
    if not path.is_file():
        raise SystemExit(f"error: the policy was saved by recipe {name!r}, but {path} does not exist")
    spec = importlib.util.spec_from_file_location(f"recipes_{name}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while building Config
    spec.loader.exec_module(module)
    return module


def _tuples(value: Any) -> Any:
    """JSON's lists back into the tuples the recipes' configs hold."""
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def recipe_config(module: ModuleType, config: dict[str, Any], **overrides: Any):
    """The recipe's ``Config`` from config.json's values, with ``overrides`` on top."""
    fields = {f.name for f in dataclasses.fields(module.Config)}
    values = {k: _tuples(v) for k, v in config.items() if k in fields}
    return dataclasses.replace(module.Config(**values), **overrides)


def checkpoint_agent(module: ModuleType, run: Path, *, method: str, **overrides: Any):
    """The recipe's ``Config`` and agent as training left them in ``run/checkpoint.pt`` (for the
    probes that read more than the saved policy); a run of another ``method`` is refused."""
    config = json.loads((run / "config.json").read_text())
    if config.get("method") != method:
        raise SystemExit(f"error: {run} is a {config.get('method')!r} run; the probe reads {method.upper()} runs")
    cfg = recipe_config(module, config, **overrides)
    agent = module.make_agent(cfg, module.make_env(cfg, num_envs=1), torch.device("cpu"))
    agent.load_state_dict(torch.load(run / "checkpoint.pt", weights_only=False)["agent"])
    return cfg, agent


def _hiro_agent(path: Path, policy) -> SimpleNamespace:
    """What the HIRO recipes' evaluate() reads from their agent: the policy and its env transforms."""
    return SimpleNamespace(policy=policy, make_transforms=lambda: policy_transforms(path),
                           wrap_env=lambda env: policy_env(path, env))


def _subgoals(episode, dims=slice(0, 2)):
    refreshed = episode["goal_refreshed"].squeeze(-1)
    return (episode["observation"][..., dims] + episode["goal"][..., :2])[refreshed]


def evaluate_hiro_point(module: ModuleType, cfg, path: Path) -> Evaluation:
    cfg = module.with_task_defaults(cfg)
    policy = load_policy(path, policy_env(path, module.make_env(cfg, 1)))
    metrics, episode = module.evaluate(_hiro_agent(path, policy), cfg)
    arena = module.make_env(cfg, 1)

    def draw(png: Path, ep, t: int) -> None:
        from torchrl_hrl.plotting import plot_topdown

        positions = torch.cat([ep["observation"][:1], ep["next", "observation"][:t]])
        plot_topdown(png, positions=positions, subgoals=_subgoals(ep[: t + 1]), target=cfg.eval_target,
                     walls=arena.walls, success_radius=arena.success_radius, title=f"step {t}",
                     bounds=(arena.bounds_low.tolist(), arena.bounds_high.tolist()))

    return Evaluation(metrics, episode.cpu(), draw)


def evaluate_hiro_ant(module: ModuleType, cfg, path: Path) -> Evaluation:
    from torchrl_hrl.envs.ant_maze import plot_task

    info = module.task(cfg)
    policy = load_policy(path, policy_env(path, module.base_env_factory(cfg)()))
    metrics, episode = module.evaluate(_hiro_agent(path, policy), cfg, info)
    target = list(info.EVAL_TARGETS)[-1] if info.EVAL_TARGETS else None

    def draw(png: Path, ep, t: int) -> None:
        positions = torch.cat([ep["observation"][:1, :2], ep["next", "observation"][:t, :2]])
        plot_task(info, png, positions=positions, subgoals=_subgoals(ep[: t + 1]), target=target,
                  title=f"{cfg.env}, step {t}")

    return Evaluation(metrics, episode.cpu(), draw)


def evaluate_goal_relabel(module: ModuleType, cfg, path: Path) -> Evaluation:
    """The method whose actor policy.pt holds (the last one trained), under its eval/ names."""
    method = policy_info(path)["builder_kwargs"]["method"]
    policy = load_policy(path, module.make_env(cfg, 1))
    return Evaluation({f"eval/{method}_{k}": v for k, v in module.evaluate(policy, cfg).items()})


def _saved_norm(path: Path) -> dict[str, torch.Tensor]:
    """The observation normaliser's statistics the policy was trained with."""
    facts = policy_info(path)["builder_kwargs"]["observation_transforms"]
    norm = next(f for f in facts if f["type"] == "ObservationNorm")
    return {k: torch.tensor(norm[k], dtype=torch.float32) for k in ("loc", "scale")}


def evaluate_gasil_mujoco(module: ModuleType, cfg, path: Path) -> Evaluation:
    """The recipe's evaluation env (delayed reward, the saved normaliser), seeded as in training."""
    env = module.make_env(cfg, _saved_norm(path))
    env.set_seed(cfg.seed + 10_000)
    metrics = module.evaluate(env, load_policy(path, env), cfg)

    def frames(every: int):
        return _rendered_episode(path, module.ENVS[cfg.env], cfg, every)

    return Evaluation(metrics, frames=frames)


@torch.no_grad()
def _rendered_episode(path: Path, gym_id: str, cfg, every: int):
    """The first evaluation episode as MuJoCo renders it, a frame every ``every`` steps (kept
    one at a time: a whole episode of 480 x 480 pictures would not fit in memory)."""
    from torchrl.envs import GymEnv

    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"  # headless rendering
    env = policy_env(path, GymEnv(gym_id, max_episode_steps=cfg.max_episode_steps,
                                  from_pixels=True, pixels_only=False))
    env.set_seed(cfg.seed + 10_000)
    policy = load_policy(path, env)
    td = env.reset()
    frames = [td["pixels"]]
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for t in tqdm(range(1, cfg.max_episode_steps + 1), desc="render", unit="step"):
            td = env.step(policy(td))
            if t % every == 0:
                frames.append(td["next", "pixels"])
            if td["next", "done"].any():
                break
            td = step_mdp(td).exclude("pixels")
    return torch.stack(frames).numpy()


def evaluate_hac(module: ModuleType, cfg, path: Path) -> Evaluation:
    """The recipe's evaluation: a deterministic HAC episode per env, from the same seeded starts."""
    env = policy_env(path, module.make_base_env(cfg, cfg.eval_episodes).base_env)
    agent = dataclasses.replace(module.make_agent(cfg, module.make_base_env(cfg, 1), "cpu"),
                                policy=load_policy(path, env))
    metrics = module.evaluate(agent, env, cfg)
    if cfg.env != "point":
        return Evaluation(metrics)
    # One episode from the first evaluation start, in the arena's units (the policy's are scaled).
    env = policy_env(path, module.make_base_env(cfg, 1).base_env)
    env.set_seed(module.EVAL_SEED_BASE + 1000 * cfg.seed)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        episode = env.rollout(module.horizon(cfg) ** cfg.levels, agent.policy)[0]
    norm = next(f for f in policy_info(path)["builder_kwargs"]["observation_transforms"]
                if f["type"] == "ObservationNorm")
    loc, scale = norm["loc"], norm["scale"]
    arena = module.make_base_env(cfg, 1).base_env

    def draw(png: Path, ep, t: int) -> None:
        from torchrl_hrl.plotting import plot_topdown

        positions = torch.cat([ep["observation"][:1], ep["next", "observation"][:t]]) * scale + loc
        # level 0's goal is the subgoal level 1 set; drawn where it changes
        goals = ep["hac", "goal"][: t + 1, 0, :2]
        changed = torch.cat([torch.ones(1, dtype=torch.bool), (goals[1:] != goals[:-1]).any(-1)])
        plot_topdown(png, positions=positions, subgoals=goals[changed] * scale + loc,
                     target=(ep["target"][0] * scale + loc).tolist(), walls=arena.walls,
                     success_radius=arena.success_radius, title=f"HAC, step {t}",
                     bounds=(arena.bounds_low.tolist(), arena.bounds_high.tolist()))

    return Evaluation(metrics, episode.cpu(), draw)


def evaluate_hdqn_sdp(module: ModuleType, cfg, path: Path) -> Evaluation:
    """One (agent, seed) run of the study: its greedy episodes on the recipe's env."""
    name = "hdqn" if policy_info(path)["builder"] == "hdqn" else "dqn"
    policy = load_policy(path, module.make_env(name, 1))
    return Evaluation(module.evaluate(name, SimpleNamespace(policy=policy), cfg, cfg.seed))


def evaluate_hpg_ship_steering(module: ModuleType, cfg, path: Path) -> Evaluation:
    """The learner policy.pt holds (the last run trained): the recipe's greedy episodes, under its
    eval/ names."""
    info = policy_info(path)
    task, learner = info["builder_kwargs"]["task"]["goal"], info["builder"].removeprefix("hpg_")
    agent = module.make_learner(cfg, task, learner, torch.Generator().manual_seed(0), "cpu")
    if learner == "flat":
        agent = dataclasses.replace(agent, policy=load_policy(path, agent.env))
    else:  # the learner's loop runs its modules: the saved ones take their place
        torch.nn.ModuleDict({"q": agent.q, "subtasks": agent.policies}).load_state_dict(
            load_policy(path).state_dict())
    metrics = module.evaluate(agent, cfg.eval_episodes, seed=10_000 + cfg.seed)
    prefix = f"eval/{task}/{learner}"
    return Evaluation({f"{prefix}/{k}": metrics[k] for k in ("success", "return_mean")})


def evaluate_ig_credit(module: ModuleType, cfg, path: Path) -> Evaluation:
    """The recipe's evaluation env (the saved normaliser for the MuJoCo tasks), seeded as in
    training. The recipe seeds its evaluation env once per run and its sampling-mode evaluation
    draws from the training RNG, so these values are a fresh evaluation, not its last row's."""
    choice = cfg.env == "choice"
    env = module.make_env(cfg, module.eval_episodes(cfg) if choice else 1,
                          None if choice else _saved_norm(path))
    env.set_seed(cfg.seed + 10_000)
    return Evaluation(module.evaluate(env, load_policy(path, env), cfg))


def evaluate_igasil_pettingzoo(module: ModuleType, cfg, path: Path) -> Evaluation:
    """The matrix games' greedy joint action, or predator-prey's greedy episodes (and, for a
    video, the first of them again: the recipe's evaluation env is seeded the same way each time)."""
    policy = load_policy(path, module.make_env(cfg))
    metrics = module.evaluate(SimpleNamespace(policy=policy), cfg)
    if cfg.env in module.MATRIX:
        return Evaluation(metrics)
    from torchrl_hrl.envs.predator_prey import plot_episode

    @torch.no_grad()
    def first_episode():
        env = module.make_env(cfg)
        env.set_seed(cfg.seed + 10_000)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            episode = env.rollout(10_000, policy, break_when_any_done=True)
        env.close()
        return episode.cpu()

    def draw(png: Path, ep, t: int) -> None:
        obs = torch.cat([ep["predator", "observation"][:1], ep["next", "predator", "observation"][:t]])
        payoff = ep["next", "predator", "info", "capture_payoff"][:t, 0].sum().item()
        plot_episode(png, obs, payoff=payoff, title=f"{cfg.method}, step {t}")

    return Evaluation(metrics, first_episode, draw)


def evaluate_qpd_pettingzoo(module: ModuleType, cfg, path: Path) -> Evaluation:
    """The recipe's greedy episodes (QPD's policy behind its observation windows). The recipe
    builds a fresh evaluation env seeded ``seed + 10000`` for every evaluation, so with the run's
    seed these values are its final evaluation row."""
    probe = module.make_env(cfg, num_envs=1)
    agent = SimpleNamespace(policy=load_policy(path, policy_env(path, probe)))
    probe.close()
    if policy_transforms(path) is not None:  # the recipe's env adds them to the task env
        agent.make_transforms = functools.partial(policy_transforms, path)
    return Evaluation(module.evaluate(agent, cfg))


#: recipe name -> evaluate(recipe module, config, policy path).
EVALUATORS: dict[str, Callable[[ModuleType, Any, Path], Evaluation]] = {
    "hiro_point": evaluate_hiro_point,
    "hiro_ant": evaluate_hiro_ant,
    "goal_relabel": evaluate_goal_relabel,
    "gasil_mujoco": evaluate_gasil_mujoco,
    "hac": evaluate_hac,
    "hdqn_sdp": evaluate_hdqn_sdp,
    "hpg_ship_steering": evaluate_hpg_ship_steering,
    "ig_credit": evaluate_ig_credit,
    "igasil_pettingzoo": evaluate_igasil_pettingzoo,
    "qpd_pettingzoo": evaluate_qpd_pettingzoo,
}


#: the recipes whose evaluation returns an episode to draw or render.
VIDEOS = ("hiro_point", "hiro_ant", "hac", "gasil_mujoco", "igasil_pettingzoo")


def video_refusal(recipe: str, cfg) -> str | None:
    """Why ``--video`` cannot show this run (``None``: it can)."""
    if recipe not in VIDEOS:
        return f"evaluate.py draws episodes of {sorted(VIDEOS)}, not {recipe!r}"
    if recipe == "hac" and cfg.env != "point":
        return f"HAC's {cfg.env} task has no top-down picture (its point task has)"
    if recipe == "igasil_pettingzoo" and cfg.env != "predator_prey":
        return f"the {cfg.env} game is one stateless step: nothing to watch (predator-prey has a picture)"
    return None


def video_path(path: Path) -> Path:
    """``path``, or the same name as .gif when an MP4 cannot be written here."""
    if path.suffix not in (".mp4", ".gif"):
        raise SystemExit(f"error: --video must end in .mp4 or .gif, got {path}")
    if path.suffix == ".mp4" and importlib.util.find_spec("imageio_ffmpeg") is None:
        gif = path.with_suffix(".gif")
        print(f"note: MP4 needs imageio-ffmpeg (pip install imageio-ffmpeg); writing {gif} instead")
        return gif
    return path


def write_video(path: Path, evaluation: Evaluation, *, every: int = 1, fps: int = 10) -> int:
    """Draw (or render) the episode at steps 0, ``every``, 2 ``every``, ... into ``path`` (MP4 or
    GIF); returns the number of frames."""
    import imageio.v3 as iio
    import numpy as np

    if evaluation.frames is not None:
        frames = list(evaluation.frames(every))
    else:
        episode = evaluation.episode() if callable(evaluation.episode) else evaluation.episode
        frames = []
        with tempfile.TemporaryDirectory() as tmp:
            png = Path(tmp) / "frame.png"
            for t in tqdm(range(0, episode.shape[0] + 1, every), desc="video", unit="frame"):
                evaluation.draw(png, episode, t)
                frames.append(iio.imread(png)[..., :3])
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gif":
        iio.imwrite(path, np.stack(frames), duration=1000 / fps, loop=0)
    else:
        iio.imwrite(path, np.stack(frames), fps=fps, codec="libx264")
    return len(frames)


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", type=Path, help="a recipe's run folder (holding config.json, policy.pt)")
    parser.add_argument("--episodes", type=int, default=None,
                        help="evaluation episodes (default: the recipe's eval_episodes)")
    parser.add_argument("--seed", type=int, default=None,
                        help="seed of the run (default: the run's; its evaluation uses seed + 10000)")
    parser.add_argument("--video", type=Path, default=None, help="write a rollout video (.mp4 or .gif)")
    parser.add_argument("--video-every", type=int, default=1,
                        help="draw every this many env steps (1: every step; drawing is slow)")
    args = parser.parse_args(argv)
    if args.video_every < 1:
        raise SystemExit(f"error: --video-every must be >= 1, got {args.video_every}")
    if args.episodes is not None and args.episodes < 1:
        raise SystemExit(f"error: --episodes must be >= 1, got {args.episodes}")
    return args


def main(argv: list[str]) -> dict[str, Any]:
    args = parse_args(argv)
    run_dir: Path = args.run_dir
    missing = [name for name in ("config.json", "policy.pt") if not (run_dir / name).is_file()]
    if missing:
        raise SystemExit(f"error: {run_dir} is not a run folder with a saved policy: no {', '.join(missing)}")
    path = run_dir / "policy.pt"
    try:
        info = policy_info(path)
    except ValueError as err:
        raise SystemExit(f"error: {err}") from None
    recipe = info["recipe"]
    if recipe not in EVALUATORS:
        raise SystemExit(f"error: {path} was saved by recipe {recipe!r}; evaluate.py knows "
                         f"{sorted(EVALUATORS)}")
    video = None if args.video is None else video_path(args.video)
    if video is not None and recipe not in VIDEOS:
        raise SystemExit(f"error: --video: {video_refusal(recipe, None)}")
    module = import_recipe(recipe)
    overrides = {k: v for k, v in (("eval_episodes", args.episodes), ("seed", args.seed)) if v is not None}
    cfg = recipe_config(module, json.loads((run_dir / "config.json").read_text()), **overrides)
    if video is not None and video_refusal(recipe, cfg) is not None:
        raise SystemExit(f"error: --video: {video_refusal(recipe, cfg)}")
    torch.manual_seed(cfg.seed)
    start = time.perf_counter()
    evaluation = EVALUATORS[recipe](module, cfg, path)
    out: dict[str, Any] = {**evaluation.metrics, "recipe": recipe, "seed": cfg.seed,
                           "episodes": cfg.eval_episodes,
                           "wall_seconds": time.perf_counter() - start}
    if video is not None:
        out["video"] = str(video)
        out["video_frames"] = write_video(video, evaluation, every=args.video_every)
    write_json(run_dir / "evaluation.json", out)
    print(json.dumps(out, indent=2, sort_keys=True))
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
