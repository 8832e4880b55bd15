"""torchrl_hrl.training.train: the loop every collecting recipe runs.

A real (small) learner on a real collector: a linear reward model fitted by SGD on the frames of
PointNavEnv collected by TorchRL's Collector with a random policy.
"""

from __future__ import annotations

import os
import signal
from dataclasses import dataclass

import pytest
import torch
from recipes_util import rows, without_time
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs.utils import RandomPolicy

from torchrl_hrl.envs import PointNavEnv
from torchrl_hrl.experiment import load_replay_buffer_state, replay_buffer_state
from torchrl_hrl.training import LoopState, Run, RunConfig, train


@dataclass
class Config(RunConfig):
    total_frames: int = 600
    eval_every: int = 200
    checkpoint_every: int = 200


class RewardModel:
    """Fits next reward ~ w . observation by SGD on a replay buffer: small, real, stateful."""

    def __init__(self):
        self.model = nn.Linear(2, 1)
        self.optim = torch.optim.SGD(self.model.parameters(), lr=1e-3)
        self.buffer = ReplayBuffer(storage=LazyTensorStorage(10_000), batch_size=32)

    def step(self, batch, state: LoopState) -> dict[str, float]:
        self.buffer.extend(batch.reshape(-1).select("observation", ("next", "reward")))
        sample = self.buffer.sample()
        loss = (self.model(sample["observation"]) - sample["next", "reward"]).pow(2).mean()
        self.optim.zero_grad()
        loss.backward()
        self.optim.step()
        return {"train/loss": loss.item(), "train/buffer": len(self.buffer)}

    def evaluate(self, state: LoopState) -> dict[str, float]:
        return {"eval/weight_norm": self.model.weight.norm().item()}

    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "optim": self.optim.state_dict(),
                "buffer": replay_buffer_state(self.buffer)}

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.optim.load_state_dict(state["optim"])
        load_replay_buffer_state(self.buffer, state["buffer"])


def run_once(out, *, total_frames=600, resume=False, step_hook=None):
    cfg = Config(out=str(out), resume=resume, total_frames=total_frames)
    run = Run.start("test", cfg)
    agent = RewardModel()
    state = LoopState.from_dict(run.restore(agent))
    env = PointNavEnv(batch_size=[2], max_steps=20)
    env.set_seed(cfg.seed + state.frames)
    collector = Collector(env, RandomPolicy(env.full_action_spec), frames_per_batch=100,
                          total_frames=cfg.total_frames - state.frames)

    def step(batch, st):
        out = agent.step(batch, st)
        if step_hook is not None:
            step_hook(st)
        return out

    state = train(collector, agent, step, run=run, state=state, total_frames=cfg.total_frames,
                  eval_every=cfg.eval_every, checkpoint_every=cfg.checkpoint_every,
                  evaluate=agent.evaluate, policy=agent.model, update_weights=False, desc="test")
    return run, state


def test_logs_every_batch_and_evaluates_on_schedule(tmp_path):
    run, state = run_once(tmp_path / "a")
    rs = rows(tmp_path / "a" / "metrics.csv")
    assert [float(r["frames"]) for r in rs] == [100.0 * i for i in range(1, 7)]
    assert all(r["train/loss"] != "" for r in rs)
    assert [r["frames"] for r in rs if r["eval/weight_norm"] != ""] == ["200.0", "400.0", "600.0"]
    assert all(r["time/frames_per_second"] != "" for r in rs)
    assert state.frames == 600 and state.batches == 6
    assert (tmp_path / "a" / "checkpoint.pt").exists() and (tmp_path / "a" / "policy.pt").exists()
    policy = torch.load(tmp_path / "a" / "policy.pt", weights_only=True)["policy"]
    assert set(policy) == {"weight", "bias"}


def test_same_seed_same_rows_and_resume_matches_uninterrupted(tmp_path):
    run_once(tmp_path / "a")
    run_once(tmp_path / "b")
    ra, rb = rows(tmp_path / "a" / "metrics.csv"), rows(tmp_path / "b" / "metrics.csv")
    assert without_time(ra) == without_time(rb)
    # Stop at 400 frames, resume to 600: no duplicated rows, the same frames column.
    run_once(tmp_path / "c", total_frames=400)
    run_once(tmp_path / "c", total_frames=600, resume=True)
    rc = rows(tmp_path / "c" / "metrics.csv")
    assert [r["frames"] for r in rc] == [r["frames"] for r in ra]
    # The learner's state (model, optimiser, buffer, RNG) carried over: the first rows agree.
    assert without_time(rc)[:4] == without_time(ra)[:4]


def test_sigterm_writes_checkpoint_and_exits_cleanly(tmp_path, capsys):
    def hook(st):
        if st.batches == 3:
            os.kill(os.getpid(), signal.SIGTERM)

    with pytest.raises(SystemExit) as exc:
        run_once(tmp_path / "s", step_hook=hook)
    assert exc.value.code == 128 + signal.SIGTERM
    assert "stopped by SIGTERM at 300 frames" in capsys.readouterr().out
    ckpt = torch.load(tmp_path / "s" / "checkpoint.pt", weights_only=True)
    assert ckpt["loop"]["frames"] == 300
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler is put back
    _, state = run_once(tmp_path / "s", resume=True)
    assert state.frames == 600
    assert [float(r["frames"]) for r in rows(tmp_path / "s" / "metrics.csv")] == [100.0 * i for i in range(1, 7)]


def test_non_finite_loss_stops_the_run_with_the_frame(tmp_path):
    def hook(st):
        if st.batches == 2:
            raise_nan[0] = True

    raise_nan = [False]
    original = RewardModel.step

    def step(self, batch, st):
        out = original(self, batch, st)
        hook(st)
        return {**out, "train/loss": float("nan")} if raise_nan[0] else out

    RewardModel.step = step
    try:
        with pytest.raises(FloatingPointError, match="non-finite train/loss at frame 200"):
            run_once(tmp_path / "n")
    finally:
        RewardModel.step = original


def test_buffer_checkpoint_holds_only_the_stored_rows(tmp_path):
    agent = RewardModel()
    env = PointNavEnv(batch_size=[2], max_steps=20)
    agent.buffer.extend(env.rollout(10, RandomPolicy(env.full_action_spec)).reshape(-1)
                        .select("observation", ("next", "reward")))
    compact = tmp_path / "compact.pt"
    full = tmp_path / "full.pt"
    torch.save(replay_buffer_state(agent.buffer), compact)
    torch.save(agent.buffer.state_dict(), full)
    assert compact.stat().st_size * 20 < full.stat().st_size  # 20 of 10,000 rows
    other = RewardModel()
    load_replay_buffer_state(other.buffer, torch.load(compact, weights_only=True))
    assert len(other.buffer) == 20
    assert torch.equal(other.buffer.storage[:20]["observation"], agent.buffer.storage[:20]["observation"])
    # Writing goes on at the same cursor.
    more = agent.buffer.storage[:3].clone()
    assert agent.buffer.extend(more).tolist() == other.buffer.extend(more).tolist() == [20, 21, 22]


def test_buffer_checkpoint_keeps_trajectory_items_whole():
    """A buffer of [T]-long trajectories comes back with [B, T] samples."""
    import tensordict

    rb = ReplayBuffer(storage=LazyTensorStorage(100), batch_size=4)
    rb.extend(tensordict.TensorDict(x=torch.arange(30.0).reshape(6, 5), batch_size=[6, 5]))
    other = ReplayBuffer(storage=LazyTensorStorage(100), batch_size=4)
    load_replay_buffer_state(other, replay_buffer_state(rb))
    assert len(other) == 6
    assert other.sample()["x"].shape == rb.sample()["x"].shape == (4, 5)
    assert torch.equal(other.storage[:6]["x"], rb.storage[:6]["x"])
