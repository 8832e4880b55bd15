"""HIRO's components on per-agent data: a group sub-tensordict of batch [*B, n_agents], shared
done and step count at the root, as TorchRL's multi-agent envs lay it out."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from torchrl_hrl.data import SegmentBuilder
from torchrl_hrl.hiro import GoalSpace, TD3Settings, make_hiro
from torchrl_hrl.modules import GoalRefresh
from torchrl_hrl.modules.networks import make_actor, make_critic, spec_bounds
from torchrl_hrl.transforms import GoalTransition, IntrinsicReward, OffPolicyGoalCorrection

N_AGENTS, C = 3, 3
OBS, GOAL, ACT = ("agents", "observation"), ("agents", "goal"), ("agents", "action")
NEXT_OBS, NEXT_GOAL = ("next", "agents", "observation"), ("next", "agents", "goal")
SEG_OBS, SEG_ACT = ("segment", "agents", "observation"), ("segment", "agents", "action")


class GroupPointEnv(EnvBase):
    """Points moving by 0.5 * action, one per agent, in a group "agents" of batch [*B, n_agents].

    Per-agent observation, action and reward; done / terminated / truncated shared at the root.
    """

    def __init__(
        self,
        n_agents: int = N_AGENTS,
        batch_size=(),
        max_steps: int = 7,
        per_agent_bounds: bool = True,
    ):
        super().__init__(batch_size=torch.Size(batch_size))
        bs, group = self.batch_size, (*self.batch_size, n_agents)
        self.n_agents, self.max_steps = n_agents, max_steps
        self.observation_spec = Composite(
            agents=Composite(observation=Unbounded((*group, 2)), shape=group), shape=bs
        )
        # Agent i moves within [-(i + 1), i + 1]: per-agent bounds.
        high = torch.arange(1.0, n_agents + 1) if per_agent_bounds else torch.ones(n_agents)
        high = high.unsqueeze(-1).expand(*group, 2)
        self.action_spec = Composite(
            agents=Composite(action=Bounded(-high, high, shape=(*group, 2)), shape=group), shape=bs
        )
        self.reward_spec = Composite(
            agents=Composite(reward=Unbounded((*group, 1)), shape=group), shape=bs
        )
        flag = Categorical(2, (*bs, 1), dtype=torch.bool)
        self.full_done_spec = Composite(
            done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=bs
        )
        self.pos = torch.zeros(*group, 2)
        self.t = torch.zeros(*bs, 1, dtype=torch.long)
        self.rng = torch.Generator().manual_seed(0)

    def _set_seed(self, seed):
        self.rng = torch.Generator().manual_seed(seed)

    def _reset(self, tensordict=None):
        bs, group = self.batch_size, (*self.batch_size, self.n_agents)
        mask = None if tensordict is None else tensordict.get("_reset", None)
        mask = torch.ones(*bs, 1, dtype=torch.bool) if mask is None else mask.reshape(*bs, 1)
        self.pos = torch.where(
            mask.unsqueeze(-1), torch.randn(*group, 2, generator=self.rng), self.pos
        )
        self.t = torch.where(mask, 0, self.t)
        no = torch.zeros(*bs, 1, dtype=torch.bool)
        return TensorDict(
            agents=TensorDict(observation=self.pos.clone(), batch_size=group),
            done=no,
            terminated=no.clone(),
            truncated=no.clone(),
            batch_size=bs,
        )

    def _step(self, tensordict):
        bs, group = self.batch_size, (*self.batch_size, self.n_agents)
        self.pos = self.pos + 0.5 * tensordict[ACT]
        self.t = self.t + 1
        end = self.t >= self.max_steps
        agents = TensorDict(
            observation=self.pos.clone(),
            reward=-self.pos.norm(dim=-1, keepdim=True),
            batch_size=group,
        )
        return TensorDict(
            agents=agents,
            done=end.clone(),
            terminated=torch.zeros_like(end),
            truncated=end,
            batch_size=bs,
        )


def hiro_env(batch_size=(2,), **kwargs):
    env = GroupPointEnv(batch_size=batch_size, **kwargs)
    env.set_seed(0)
    return TransformedEnv(
        env,
        Compose(
            StepCounter(),
            GoalTransition([0, 1], observation_key=OBS, goal_key=GOAL),
            IntrinsicReward([0, 1], observation_key=OBS, goal_key=GOAL),
        ),
    )


class _Toward(torch.nn.Module):
    """A relative goal of a third of the way back to the origin."""

    def forward(self, observation):
        return -observation / 3


def hierarchical_policy():
    high = TensorDictModule(_Toward(), in_keys=[OBS], out_keys=[GOAL])
    low = TensorDictModule(
        lambda observation, goal: goal.clamp(-1, 1), in_keys=[OBS, GOAL], out_keys=[ACT]
    )
    return TensorDictSequential(GoalRefresh(high, C, goal_key=GOAL), low)


def rollout(steps=12, batch_size=(2,)):
    env = hiro_env(batch_size)
    with torch.no_grad():
        return env.rollout(steps, hierarchical_policy(), break_when_any_done=False)


# ---------------------------------------------------------------------- bounds and outputs
def test_spec_bounds_keep_one_box_per_agent():
    spec = GroupPointEnv(batch_size=(4,)).full_action_spec
    low, high = spec_bounds(spec[ACT], batch_dims=spec.ndim)
    assert high.shape == (N_AGENTS, 2)
    assert torch.equal(high[:, 0], torch.tensor([1.0, 2.0, 3.0])) and torch.equal(low, -high)
    with pytest.raises(ValueError, match="differ along.*batch_dims"):
        spec_bounds(spec[ACT])  # dropping the agent dim would give every agent agent 0's box
    with pytest.raises(ValueError, match="batch_dims"):
        spec_bounds(spec[ACT], batch_dims=3)


def test_a_shared_actor_acts_inside_each_agents_own_box():
    spec = GroupPointEnv(batch_size=(4,)).full_action_spec
    actor = make_actor([OBS], ACT, spec[ACT], 2, num_cells=(8,), batch_dims=spec.ndim)
    last = [m for m in actor.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(50.0)  # saturate: the action is each agent's upper bound
    td = actor(TensorDict({OBS: torch.randn(4, N_AGENTS, 2)}, batch_size=[4]))
    torch.testing.assert_close(td[ACT][..., 0], torch.tensor([1.0, 2.0, 3.0]).expand(4, N_AGENTS))


def test_critic_writes_its_value_in_the_inputs_group():
    critic = make_critic([OBS, GOAL, ACT], 6, num_cells=(8,))
    assert critic.out_keys == [("agents", "state_action_value")]
    td = TensorDict(
        {
            OBS: torch.zeros(5, N_AGENTS, 2),
            GOAL: torch.zeros(5, N_AGENTS, 2),
            ACT: torch.zeros(5, N_AGENTS, 2),
        },
        batch_size=[5],
    )
    td.get("agents").batch_size = [5, N_AGENTS]
    assert critic(td)["agents", "state_action_value"].shape == (5, N_AGENTS, 1)
    assert make_critic([OBS, "state"], 6).out_keys == ["state_action_value"]  # mixed: the root


# ---------------------------------------------------------------------- goal refresh
def test_root_step_counter_refreshes_every_agents_goal():
    high = TensorDictModule(lambda observation: observation + 1.0, in_keys=[OBS], out_keys=[GOAL])
    refresh = GoalRefresh(high, c=2, goal_key=GOAL)
    assert refresh.refresh_key == ("agents", "goal_refreshed")  # beside the goal
    td = TensorDict(
        {
            OBS: torch.zeros(3, N_AGENTS, 2),
            GOAL: torch.full((3, N_AGENTS, 2), 5.0),
            "step_count": torch.tensor([[0], [1], [2]]),
        },
        batch_size=[3],
    )
    td.get("agents").batch_size = [3, N_AGENTS]
    out = refresh(td)
    flags = out["agents", "goal_refreshed"]
    assert flags.shape == (3, N_AGENTS, 1)
    assert torch.equal(
        flags.squeeze(-1), torch.tensor([True, False, True]).unsqueeze(-1).expand(3, N_AGENTS)
    )
    assert torch.equal(out[GOAL][1], torch.full((N_AGENTS, 2), 5.0))
    assert torch.equal(out[GOAL][0], torch.ones(N_AGENTS, 2))
    with pytest.raises(ValueError, match="does not lead the goal's batch shape"):
        refresh(td.exclude("step_count").set("step_count", torch.zeros(3, 2, 1, dtype=torch.long)))


# ---------------------------------------------------------------------- env transforms
def test_grouped_goal_transforms_pass_check_env_specs_single_and_serial():
    env = hiro_env()
    check_env_specs(env, seed=0)
    for spec in (env.full_observation_spec, env.full_state_spec):
        assert spec["agents"].shape == (2, N_AGENTS)  # declared inside the group, with its shape
        assert spec[GOAL].shape == (2, N_AGENTS, 2)
    assert env.full_observation_spec["agents", "intrinsic_reward"].shape == (2, N_AGENTS, 1)
    serial = SerialEnv(2, lambda: hiro_env(batch_size=()))
    check_env_specs(serial, seed=0)
    serial.close()


def test_grouped_transition_and_reward_per_agent():
    td = rollout(steps=5)
    s, g, s_next = td[OBS], td[GOAL], td[NEXT_OBS]
    torch.testing.assert_close(td[NEXT_GOAL], s + g - s_next)
    torch.testing.assert_close(
        td["next", "agents", "intrinsic_reward"], -(s + g - s_next).norm(dim=-1, keepdim=True)
    )
    assert env_reward_untouched(td)


def env_reward_untouched(td):
    return torch.equal(td["next", "agents", "reward"], -td[NEXT_OBS].norm(dim=-1, keepdim=True))


def test_root_reset_zeroes_every_agents_goal_of_that_env_only():
    env = hiro_env()
    td = env.reset()
    td[GOAL] = torch.ones(2, N_AGENTS, 2)
    td[ACT] = torch.zeros(2, N_AGENTS, 2)
    td = step_mdp(env.step(td))
    carried = td[GOAL].clone()  # s + g - s' with s' = s: (1, 1) up to rounding
    td["_reset"] = torch.tensor([[True], [False]])
    out = env.reset(td)
    assert torch.equal(out[GOAL][0], torch.zeros(N_AGENTS, 2))
    assert torch.equal(out[GOAL][1], carried[1])
    torch.testing.assert_close(carried[1], torch.ones(N_AGENTS, 2))


# ---------------------------------------------------------------------- segments
def flat_frames(frames, agent):
    """Agent ``agent``'s frames with flat keys, its reward, the shared done."""
    keys = {
        "observation": OBS,
        "goal": GOAL,
        "action": ACT,
        "goal_refreshed": ("agents", "goal_refreshed"),
        ("next", "observation"): NEXT_OBS,
        ("next", "reward"): ("next", "agents", "reward"),
    }
    out = TensorDict(
        {k: frames[v][..., agent, :] for k, v in keys.items()}, batch_size=frames.batch_size
    )
    for k in ("done", "terminated", "truncated"):
        out["next", k] = frames["next", k]
    return out


def grouped_builder():
    return SegmentBuilder(
        C, hi_keys=[OBS], goal_key=GOAL, action_key=ACT, reward_key=("next", "agents", "reward")
    )


def test_segments_from_per_agent_flags_match_each_agents_own_stream():
    frames = rollout(steps=12)  # 7-step episodes: segments of 3, 3, 1, ... and a cut one
    builder = grouped_builder()
    out = builder(frames[:, :8])
    out = torch.cat([out, builder(frames[:, 8:])])
    assert builder.refresh_key == ("agents", "goal_refreshed")
    for agent in range(N_AGENTS):
        reference = SegmentBuilder(C)
        ref = reference(flat_frames(frames[:, :8], agent))
        ref = torch.cat([ref, reference(flat_frames(frames[:, 8:], agent))])
        mine = out[out["segment", "agent"] == agent]
        assert mine.batch_size == ref.batch_size and ref.numel() > 0
        for k_mine, k_ref in (
            (OBS, "observation"),
            (GOAL, "goal"),
            (NEXT_OBS, ("next", "observation")),
            (("next", "agents", "reward"), ("next", "reward")),
            (("next", "done"), ("next", "done")),
            (SEG_OBS, ("segment", "observation")),
            (SEG_ACT, ("segment", "action")),
            (("segment", "mask"), ("segment", "mask")),
        ):
            assert torch.equal(mine[k_mine], ref[k_ref]), k_mine


def test_agents_with_their_own_refresh_steps_get_their_own_segments():
    frames = rollout(steps=6, batch_size=(1,))
    # Agent 1 refreshes one step later than the others: its first frame is an orphan.
    flags = frames["agents", "goal_refreshed"].clone()
    flags[:, :, 1] = torch.roll(flags[:, :, 1], 1, dims=1)
    flags[:, 0, 1] = False
    frames["agents", "goal_refreshed"] = flags
    out = grouped_builder()(frames)
    starts = {
        a: out["segment", "length"][out["segment", "agent"] == a].tolist() for a in range(N_AGENTS)
    }
    assert starts == {0: [3, 3], 1: [3], 2: [3, 3]}
    agent1 = out[out["segment", "agent"] == 1]
    assert torch.equal(agent1[OBS], frames[OBS][0, 1, 1].unsqueeze(0))


def test_per_agent_flags_at_the_root_are_refused():
    frames = rollout(steps=6)
    frames["goal_refreshed"] = frames["agents", "goal_refreshed"]  # [E, T, n, 1] outside the group
    with pytest.raises(ValueError, match="group's sub-tensordict"):
        SegmentBuilder(
            C,
            hi_keys=[OBS],
            goal_key=GOAL,
            action_key=ACT,
            refresh_key="goal_refreshed",
            reward_key=("next", "agents", "reward"),
        )(frames)


# ---------------------------------------------------------------------- goal correction
def test_correction_with_grouped_keys_matches_flat_keys():
    torch.manual_seed(0)
    frames = rollout(steps=12)
    segments = grouped_builder()(frames)
    actor_net = torch.nn.Linear(4, 2)

    def correct(keys, data):
        obs, goal, act = keys
        actor = TensorDictModule(
            lambda o, g: actor_net(torch.cat([o, g], -1)), in_keys=[obs, goal], out_keys=[act]
        )
        fix = OffPolicyGoalCorrection(
            actor,
            [0, 1],
            -2.0,
            2.0,
            -3.0,
            3.0,
            observation_key=obs,
            goal_key=goal,
            action_key=act,
            generator=torch.Generator().manual_seed(0),
        )
        return fix, fix(data.clone())

    fix, grouped = correct((OBS, GOAL, ACT), segments)
    assert fix.next_observation_key == NEXT_OBS and fix.segment_action_key == SEG_ACT
    flat = TensorDict(
        {
            "observation": segments[OBS],
            "goal": segments[GOAL],
            ("next", "observation"): segments[NEXT_OBS],
            ("segment", "observation"): segments[SEG_OBS],
            ("segment", "action"): segments[SEG_ACT],
            ("segment", "mask"): segments["segment", "mask"],
        },
        batch_size=segments.batch_size,
    )
    _, flat = correct(("observation", "goal", "action"), flat)
    assert torch.equal(grouped[GOAL], flat["goal"])
    assert torch.equal(grouped["agents", "correction", "index"], flat["correction", "index"])
    assert (grouped["agents", "correction", "index"] != 0).any()  # the test relabels something


# ---------------------------------------------------------------------- the assembly
def grouped_hiro(base, **kwargs):
    return make_hiro(
        base.full_observation_spec,
        base.full_action_spec,
        GoalSpace([0, 1], [-2, -2], [2, 2]),
        c=C,
        high_keys=[OBS],
        td3=TD3Settings(num_cells=(8,), batch_size=4),
        observation_key=OBS,
        goal_key=GOAL,
        action_key=ACT,
        reward_key=("agents", "reward"),
        **kwargs,
    )


@pytest.mark.parametrize("per_agent_bounds", [True, False])
def test_make_hiro_trains_both_levels_on_grouped_specs(per_agent_bounds):
    torch.manual_seed(0)
    base = GroupPointEnv(batch_size=(2,), per_agent_bounds=per_agent_bounds)
    base.set_seed(0)
    agent = grouped_hiro(base, correction=not per_agent_bounds)
    assert torch.equal(
        agent.action_spec.space.high[:, 0], base.full_action_spec[ACT].space.high[0, :, 0]
    )
    env = agent.wrap_env(base)
    frames = env.rollout(12, agent.policy, break_when_any_done=False)
    assert (frames[ACT].abs() <= agent.action_spec.space.high).all()  # each agent in its box
    # 2 envs x 3 agents, 7-step episodes, c = 3: segments of 3, 3, 1, then 3 (2 frames carried).
    assert agent.extend(frames) == 2 * N_AGENTS * 4
    assert len(agent.low_buffer) == 2 * 12
    metrics = agent.update(low_updates=2, high_updates=2)
    for key in ("train/low_loss_qvalue", "train/low_loss_actor", "train/high_loss_qvalue"):
        assert torch.isfinite(torch.tensor(metrics[key])), key
    assert ("train/high_relabel_fraction" in metrics) == (not per_agent_bounds)


def test_make_hiro_refuses_the_correction_with_per_agent_bounds():
    with pytest.raises(ValueError, match="same action bounds for every agent"):
        grouped_hiro(GroupPointEnv(batch_size=(2,)))
