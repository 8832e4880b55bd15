"""GCSLLoss (torchrl_hrl/objectives/gcsl.py), the goal-relabel assembly (torchrl_hrl/goal_relabel.py)
and a fast GCSL learning test."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from recipes_util import load_recipe
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import ProbabilisticActor, TanhNormal

from torchrl_hrl.envs import PointNavEnv
from torchrl_hrl.goal_relabel import METHODS, GCSLAgent, TD3GoalAgent, make_goal_relabel_agent
from torchrl_hrl.modules.networks import make_actor
from torchrl_hrl.objectives.gcsl import GCSLLoss

torch.set_num_threads(1)
SPEC = Bounded(-1.0, 1.0, shape=(2,))


def actor(goal="goal"):
    return make_actor(["observation", goal], "action", SPEC, 4, num_cells=(16,))


def batch(n=6, goal="goal"):
    return TensorDict({"observation": torch.randn(n, 2), goal: torch.randn(n, 2),
                       "action": torch.rand(n, 2) * 2 - 1}, batch_size=[n])


def test_loss_is_the_mse_to_the_stored_action_and_trains_only_the_actor():
    torch.manual_seed(0)
    net = actor()
    loss = GCSLLoss(net)
    data = batch()
    stored = data["action"].clone()
    out = loss(data)
    assert list(out.keys()) == ["loss_bc"]
    with torch.no_grad():
        pred = net(data.clone())["action"]
    assert torch.allclose(out["loss_bc"], ((pred - stored) ** 2).mean())
    assert torch.equal(data["action"], stored)  # the batch keeps the action it is imitating
    out["loss_bc"].backward()
    grads = [p.grad for p in loss.actor_network_params.values(True, True) if p.requires_grad]
    assert grads and all(g is not None and torch.isfinite(g).all() for g in grads)
    # Imitating the actor's own actions costs nothing.
    data["action"] = pred
    assert loss(data)["loss_bc"].item() < 1e-10


def test_the_goal_changes_the_loss():
    torch.manual_seed(0)
    loss = GCSLLoss(actor())
    data = batch()
    other = data.clone()
    other["goal"] = other["goal"] + 3.0
    assert loss(data)["loss_bc"].item() != loss(other)["loss_bc"].item()


class Cat(nn.Sequential):
    def forward(self, *inputs):
        return super().forward(torch.cat(inputs, -1))


def test_gaussian_log_likelihood_for_a_probabilistic_actor():
    torch.manual_seed(0)
    module = TensorDictModule(Cat(nn.Linear(4, 4), NormalParamExtractor()),
                              in_keys=["observation", "goal"], out_keys=["loc", "scale"])
    prob_actor = ProbabilisticActor(module, in_keys=["loc", "scale"], spec=SPEC, distribution_class=TanhNormal,
                                    return_log_prob=False)
    loss = GCSLLoss(prob_actor)
    data = batch()
    data["action"] = data["action"].clamp(-0.9, 0.9)
    value = loss(data)["loss_bc"]
    with torch.no_grad():
        dist = prob_actor.get_dist(data.clone())
        expected = -dist.log_prob(data["action"]).mean()
    assert torch.allclose(value, expected, atol=1e-5)


def test_goal_is_a_configurable_checked_key():
    assert set(GCSLLoss._AcceptedKeys.__dataclass_fields__) == {"action", "pad_mask", "goal"}
    loss = GCSLLoss(actor("target"), goal_key="target")
    assert loss.tensor_keys.goal == "target"
    assert loss(batch(goal="target"))["loss_bc"].shape == ()
    with pytest.raises(ValueError, match="not an input of the actor"):
        GCSLLoss(actor("target"))  # the default goal key "goal" is not read by this actor
    with pytest.raises(ValueError, match="not an input of the actor"):
        loss.set_keys(goal="elsewhere")
    with pytest.raises(ValueError):
        loss.set_keys(horizon="h")  # unknown key names are refused (TorchRL's set_keys)
    with pytest.raises(KeyError, match="no goal"):
        GCSLLoss(actor())(batch().exclude("goal"))


def test_constructor_arguments_are_checked():
    with pytest.raises(TypeError, match="actor_network"):
        GCSLLoss(nn.Linear(4, 2))
    with pytest.raises(ValueError, match="loss_function"):
        GCSLLoss(actor(), loss_function="cross_entropy")
    with pytest.raises(ValueError, match="reduction"):
        GCSLLoss(actor(), reduction="max")
    with pytest.raises(TypeError, match="goal"):
        GCSLLoss(actor(), goal_key=5)


def test_reduction_none_and_l1():
    torch.manual_seed(0)
    assert GCSLLoss(actor(), reduction="none")(batch())["loss_bc"].shape == (6, 2)
    assert GCSLLoss(actor(), loss_function="l1")(batch())["loss_bc"].shape == ()


# -- assembly -----------------------------------------------------------------------------------

def test_agent_arguments_are_checked():
    env = PointNavEnv(batch_size=[2])
    specs = env.full_observation_spec, env.full_action_spec
    with pytest.raises(ValueError, match="method must be one of"):
        make_goal_relabel_agent(*specs, "ppo", success_radius=1.0, goal_key="target")
    with pytest.raises(ValueError, match="strategy must be one of"):
        make_goal_relabel_agent(*specs, "td3_her", success_radius=1.0, goal_key="target",
                                strategy="random")
    with pytest.raises(ValueError, match="goal_key"):
        make_goal_relabel_agent(*specs, "gcsl", success_radius=1.0)  # the env's goal: "target"
    with pytest.raises(ValueError, match="success_radius"):
        make_goal_relabel_agent(*specs, "gcsl", success_radius=-1.0, goal_key="target")
    with pytest.raises(ValueError, match="batch_size"):
        make_goal_relabel_agent(*specs, "td3", success_radius=1.0, goal_key="target", batch_size=0)
    with pytest.raises(ValueError, match="action_key"):
        make_goal_relabel_agent(*specs, "td3", success_radius=1.0, goal_key="target",
                                action_key="steer")
    with pytest.raises(TypeError, match="observation_spec"):
        make_goal_relabel_agent(env.full_observation_spec["observation"], env.full_action_spec,
                                "td3", success_radius=1.0, goal_key="target")


@pytest.mark.parametrize("method", METHODS)
def test_agents_store_the_sparse_reward_and_reload(method):
    torch.manual_seed(0)
    env = PointNavEnv(batch_size=[4], max_steps=10, success_radius=1.0)
    specs = env.full_observation_spec, env.full_action_spec
    agent = make_goal_relabel_agent(*specs, method, success_radius=1.0, goal_key="target",
                                    num_cells=(8,), batch_size=8)
    assert isinstance(agent, GCSLAgent if method == "gcsl" else TD3GoalAgent)
    assert agent.method == method
    assert [f.name for f in dataclasses.fields(agent)][:3] == ["method", "actor", "policy"]
    frames = env.rollout(10, agent.policy, break_when_any_done=False)
    assert agent.extend(frames) == 40
    stored = agent.buffer.storage[:]
    assert set(stored["next", "reward"].unique().tolist()) <= {0.0, -1.0}
    assert agent.update(3)
    state = agent.state_dict()
    other = make_goal_relabel_agent(*specs, method, success_radius=1.0, goal_key="target",
                                    num_cells=(8,), batch_size=8)
    other.load_state_dict(state)
    obs = frames[:, 0].select("observation", "target")
    assert torch.equal(other.actor(obs.clone())["action"], agent.actor(obs.clone())["action"])


def test_gcsl_learns_to_reach_goals_on_a_tiny_budget(tmp_path):
    """GCSL, 2 000 frames on a 5x5 arena (radius 0.5, 25 steps): deterministic success at the
    episode's last step >= 0.6 (measured 0.95 with seed 0); the random warm-up policy scores ~0."""
    recipe = load_recipe("goal_relabel")
    cfg = recipe.parse_config(["--preset", "smoke", "--methods", "gcsl", "--arena", "5", "--max-steps", "25",
                               "--total-frames", "2000", "--warmup-frames", "400", "--eval-every", "1000",
                               "--eval-episodes", "50", "--out", str(tmp_path)])
    summary = recipe.main(cfg)
    assert summary["eval/gcsl_success"] >= 0.6
