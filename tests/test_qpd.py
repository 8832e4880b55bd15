"""QPDLoss and the multi-channel critic: Theorem 1's decomposition on random critics and padded
episodes, credit of an ignored agent, separable gradients, keys, a small learning check, seeds."""

from __future__ import annotations

import pytest
import torch
from contracts import LossContract, parametrize_layouts
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.objectives import SoftUpdate

from torchrl_hrl.objectives.qpd import ENDS, MultiChannelCritic, QPDLoss, make_qpd_critic

# Most tests never move the target critic; TorchRL warns about that on every call.
pytestmark = pytest.mark.filterwarnings("ignore:No target network updater")

SPEAKER_LISTENER = {"speaker": (1, 3, 3), "listener": (2, 5, 4)}  # name: (agents, obs, actions)


def pytest_generate_tests(metafunc):
    parametrize_layouts(metafunc)


def as_key(group, leaf):
    return (*((group,) if isinstance(group, str) else group), leaf)


def episodes(groups: dict, n: int, t: int, seed: int = 0, lengths=None) -> TensorDict:
    """``n`` padded episodes of ``t`` steps: random observations and one-hot actions per group,
    team reward and terminated flag at the root of "next", a prefix mask (zeros past the end)."""
    gen = torch.Generator().manual_seed(seed)
    if lengths is None:
        lengths = torch.randint(1, t + 1, (n,), generator=gen)
        lengths[0] = t
    mask = torch.arange(t) < torch.as_tensor(lengths)[:, None]

    def step():
        td = TensorDict(batch_size=[n, t])
        for g, (agents, obs, actions) in groups.items():
            index = torch.randint(actions, (n, t, agents), generator=gen)
            td.set(g, TensorDict(observation=torch.randn(n, t, agents, obs, generator=gen),
                                 action=torch.eye(actions)[index], batch_size=[n, t, agents]))
        return td

    nxt = step()
    nxt.set("reward", torch.randn(n, t, 1, generator=gen))
    nxt.set("terminated", (~mask | (torch.arange(t) == torch.as_tensor(lengths)[:, None] - 1))
            .unsqueeze(-1))
    out = step()
    out.set("next", nxt)
    out.set(("collector", "mask"), mask)
    return out.apply(lambda x: x * mask.reshape(*mask.shape, *[1] * (x.ndim - 2)).to(x.dtype))


def agent_networks(groups: dict, seed: int = 0) -> TensorDictSequential:
    """One Q network per group, shared by its agents (a linear map of the observation)."""
    torch.manual_seed(seed)
    return TensorDictSequential(*[
        TensorDictModule(nn.Linear(obs, actions), [as_key(g, "observation")],
                         [as_key(g, "action_value")])
        for g, (_, obs, actions) in groups.items()])


def qpd_loss(groups: dict, seed: int = 0, interactions: bool = False, **kwargs) -> QPDLoss:
    torch.manual_seed(seed)
    critic = make_qpd_critic({g: (n, obs + a) for g, (n, obs, a) in groups.items()}, num_cells=32,
                             interaction_actions={g: a for g, (_, _, a) in groups.items()}
                             if interactions else None)
    return QPDLoss(agent_networks(groups, seed), critic, groups=list(groups), **kwargs)


def decomposition_gap(loss: QPDLoss, batch: TensorDict) -> tuple[float, TensorDict]:
    """max |sum_i Q_i(t) - (Q_tot(x_t) - Q_tot(x_E))| over valid steps, relative to the largest
    |Q_tot(x_t) - Q_tot(x_E)| (x_E: the path's end)."""
    out = loss.decompose(batch)
    mask = batch["collector", "mask"]
    total = sum(out[g, "attributed_value"].sum(-1) for g in loss.groups)
    gap = out["q_tot"] - out["q_tot_end"]
    return float((total - gap)[mask].abs().max() / gap[mask].abs().max().clamp_min(1e-6)), out


group_sizes = st.tuples(st.integers(1, 3), st.integers(1, 4), st.integers(2, 4))


@settings(max_examples=60)
@given(sizes=st.lists(group_sizes, min_size=1, max_size=3), n=st.integers(1, 3),
       t=st.integers(2, 8), seed=st.integers(0, 2**16), end=st.sampled_from(ENDS),
       interactions=st.booleans())
def test_attributions_sum_to_the_q_tot_difference(sizes, n, t, seed, end, interactions):
    """Theorem 1 at the default quadrature (8 Gauss-Legendre points a segment): the agents'
    Q_i(t) sum to Q_tot(x_t) - Q_tot(x_E) within 1e-3 relative; padded steps get nothing.
    The same with the critic's action x observation products."""
    groups = {f"group{i}": s for i, s in enumerate(sizes)}
    loss = qpd_loss(groups, seed, interactions=interactions, end=end)
    batch = episodes(groups, n, t, seed)
    error, out = decomposition_gap(loss, batch)
    assert error < 1e-3
    mask = batch["collector", "mask"]
    for g in groups:
        assert out[g, "attributed_value"].shape == (n, t, groups[g][0])
        assert (out[g, "attributed_value"][~mask] == 0).all()
    last = mask.sum(-1) - 1
    last_credit = torch.cat([out[g, "attributed_value"][torch.arange(n), last] for g in groups], -1)
    if end == "last_step":
        assert (last_credit == 0).all(), "the path's last point must get no credit"
    else:
        assert last_credit.abs().amax() > 0, "the last step must get credit before the end point"


def test_the_anchored_end_is_the_final_observation_with_no_action():
    """q_tot_end is Q_tot at each episode's last next-observations with all-zero actions, and
    loss_critic_end is its mean square (what drives it to zero)."""
    loss = qpd_loss(SPEAKER_LISTENER)
    batch = episodes(SPEAKER_LISTENER, 3, 5, seed=5, lengths=[5, 2, 3])
    final = batch["next"][torch.arange(3), torch.tensor([4, 1, 2])].clone()
    for g, (n, _, a) in SPEAKER_LISTENER.items():
        final[g, "action"] = torch.zeros(3, n, a)
    critic = make_qpd_critic({g: (n, o + a) for g, (n, o, a) in SPEAKER_LISTENER.items()},
                             num_cells=32)
    loss.critic_network_params.to_module(critic)
    with torch.no_grad():
        expected = critic(final)["state_action_value"]
    torch.testing.assert_close(loss.decompose(batch)["q_tot_end"][:, 0], expected.squeeze(-1))
    torch.testing.assert_close(loss(batch)["loss_critic_end"].detach(), expected.pow(2).mean())
    origin = qpd_loss(SPEAKER_LISTENER, end="origin")
    zeros = final.apply(torch.zeros_like)
    origin.critic_network_params.to_module(critic)
    with torch.no_grad():
        at_zero = critic(zeros)["state_action_value"].squeeze(-1)
    torch.testing.assert_close(origin.decompose(batch)["q_tot_end"][:, 0], at_zero)
    # the same point for every episode (up to the rounding of a batched matmul's rows)
    torch.testing.assert_close(at_zero, at_zero[:1].expand_as(at_zero))
    for other in ("origin", "last_step"):
        assert "loss_critic_end" not in qpd_loss(SPEAKER_LISTENER, end=other)(batch).keys()
    with pytest.raises(ValueError, match="end must be"):
        qpd_loss(SPEAKER_LISTENER, end="first_step")


def test_riemann_left_converges_slower_than_gauss_legendre():
    """The authors' rule (5 left-Riemann points) is first order: coarser than Gauss-Legendre at
    the same cost, and its error falls roughly like 1 / steps."""
    batch = episodes(SPEAKER_LISTENER, 4, 10, seed=3)
    errors = {(m, k): decomposition_gap(
        qpd_loss(SPEAKER_LISTENER, 3, method=m, steps_per_segment=k), batch)[0]
        for m, k in [("gausslegendre", 5), ("riemann_left", 5), ("riemann_left", 40)]}
    assert errors["gausslegendre", 5] < 1e-3 < errors["riemann_left", 5]
    assert errors["riemann_left", 40] < errors["riemann_left", 5] / 4


class IgnoresAgent(nn.Module):
    """A critic that ignores the features of agent ``index`` of its one group."""

    def __init__(self, critic: nn.Module, n_agents: int, index: int):
        super().__init__()
        self.critic = critic
        self.register_buffer("keep", (torch.arange(n_agents) != index).float().unsqueeze(-1))

    def forward(self, observation, action):
        return self.critic(observation * self.keep, action * self.keep)


def test_an_ignored_agent_gets_no_credit():
    groups = {"agents": (3, 4, 3)}
    torch.manual_seed(0)
    inner = make_qpd_critic({"agents": (3, 7)}, num_cells=16).module
    critic = TensorDictModule(IgnoresAgent(inner, 3, index=2),
                              [("agents", "observation"), ("agents", "action")],
                              ["state_action_value"])
    loss = QPDLoss(agent_networks(groups), critic, groups=["agents"])
    credit = loss.decompose(episodes(groups, 3, 6, seed=1))["agents", "attributed_value"]
    assert (credit[..., 2] == 0).all()
    assert credit[..., :2].abs().amax() > 1e-3


def test_each_loss_reaches_only_its_network():
    loss = qpd_loss(SPEAKER_LISTENER)
    batch = episodes(SPEAKER_LISTENER, 3, 5)
    agents, critic = (list(p.values(True, True)) for p in
                      (loss.agent_network_params, loss.critic_network_params))
    for term, reached, untouched in (("loss_agents", agents, critic),
                                     ("loss_critic", critic, agents),
                                     ("loss_critic_end", critic, agents)):
        loss.zero_grad(set_to_none=True)
        loss(batch)[term].backward()
        assert all(p.grad is not None for p in reached), f"{term} misses its network"
        assert sum(float(p.grad.abs().sum()) for p in reached) > 0
        assert all(p.grad is None for p in untouched), f"{term} reaches the other network"
    trained = {id(p) for p in loss.parameters()}
    target = list(loss.target_critic_network_params.values(True, True))
    assert not any(id(p) in trained for p in target), "the target critic must not be trained"
    assert all(p.grad is None for p in target)


@pytest.mark.parametrize("flag", ["terminated", "done"])
def test_critic_target_is_td0_with_greedy_next_actions(flag):
    """loss_critic = mean over valid steps of (Q_tot(x_t) - r - gamma (1 - term) Q'(x'_{t+1}))^2
    with x'_{t+1} the next observations and each agent's argmax action there; with
    ``set_keys(terminated="done")`` a time limit (done, not terminated) stops it too."""
    loss = qpd_loss(SPEAKER_LISTENER, gamma=0.9)
    batch = episodes(SPEAKER_LISTENER, 3, 5, seed=2)
    if flag == "done":  # every episode end a time limit
        batch["next", "done"] = batch["next", "terminated"].clone()
        batch["next", "terminated"] = torch.zeros_like(batch["next", "done"])
        bootstrapped = loss(batch)["loss_critic"].detach()
        loss.set_keys(terminated="done")
    critic = make_qpd_critic({g: (n, o + a) for g, (n, o, a) in SPEAKER_LISTENER.items()},
                             num_cells=32)
    loss.critic_network_params.to_module(critic)
    agents = agent_networks(SPEAKER_LISTENER)
    nxt = agents(batch["next"].clone())
    for g, (_, _, a) in SPEAKER_LISTENER.items():
        nxt[g, "action"] = torch.eye(a)[nxt[g, "action_value"].argmax(-1)]
    with torch.no_grad():
        q = critic(batch.clone())["state_action_value"]
        y = batch["next", "reward"] + 0.9 * (~batch["next", flag]) * critic(nxt)[
            "state_action_value"]
    mask = batch["collector", "mask"]
    expected = ((q - y).squeeze(-1)[mask] ** 2).mean()
    torch.testing.assert_close(loss(batch)["loss_critic"].detach(), expected)
    if flag == "done":
        assert not torch.isclose(bootstrapped, expected)


def test_two_groups_of_different_sizes_train():
    loss = qpd_loss(SPEAKER_LISTENER)
    out = loss(episodes(SPEAKER_LISTENER, 4, 7))
    assert out["loss_critic"].isfinite() and out["loss_agents"].isfinite()
    assert out["decomposition_error"] < 1e-3


def additive_values(batch: TensorDict) -> dict:
    """A known additive team value: one smooth function of each group's own features."""
    return {
        "speaker": (batch["speaker", "observation"].sin().sum(-1)
                    + batch["speaker", "action"] @ torch.tensor([0.5, -1.0, 1.5])).sum(-1),
        "listener": (batch["listener", "observation"][..., :2].prod(-1).tanh()
                     + batch["listener", "action"] @ torch.tensor([-1.0, 0.0, 1.0, 0.5])).sum(-1),
    }


def test_the_decomposition_recovers_an_additive_team_value():
    """With gamma = 0 the critic fits Q_tot = r = q_speaker + q_listener; the attributed values
    then recover each group's q(x_t) - q(x_T)."""
    batch = episodes(SPEAKER_LISTENER, 48, 6, seed=4, lengths=[6] * 48)
    parts = additive_values(batch)
    batch["next", "reward"] = (parts["speaker"] + parts["listener"]).unsqueeze(-1)
    loss = qpd_loss(SPEAKER_LISTENER, 4, gamma=0.0, end="last_step")

    def errors():
        out = loss.decompose(batch)
        return {g: float((out[g, "attributed_value"].sum(-1) - (q - q[:, -1:])).pow(2).mean()
                         .sqrt() / (q - q[:, -1:]).std()) for g, q in parts.items()}

    assert min(errors().values()) > 0.5, "an untrained critic must not pass this check"
    optim = torch.optim.Adam(loss.critic_network_params.values(True, True), lr=1e-2)
    for _ in range(300):
        optim.zero_grad()
        loss(batch)["loss_critic"].backward()
        optim.step()
    # relative RMS error of each group's credit (about 0.06 and 0.08 after 300 steps)
    assert max(errors().values()) < 0.1, errors()


def test_anchored_credit_sums_to_q_tot_once_the_end_is_learned():
    """Trained with loss_critic + loss_critic_end, Q_tot at the end points goes to about zero
    and the agents' credit sums to Q_tot(x_t) itself (Theorem 1's reading)."""
    batch = episodes(SPEAKER_LISTENER, 48, 6, seed=4, lengths=[6] * 48)
    parts = additive_values(batch)
    batch["next", "reward"] = (parts["speaker"] + parts["listener"]).unsqueeze(-1)
    loss = qpd_loss(SPEAKER_LISTENER, 4, gamma=0.0)
    optim = torch.optim.Adam(loss.critic_network_params.values(True, True), lr=1e-2)

    def gap():
        out = loss.decompose(batch)
        total = sum(out[g, "attributed_value"].sum(-1) for g in loss.groups)
        return float((total - out["q_tot"]).abs().max() / out["q_tot"].abs().max())

    assert gap() > 0.05, "an untrained critic's end value must not already be zero"
    for _ in range(300):
        optim.zero_grad()
        out = loss(batch)
        (out["loss_critic"] + out["loss_critic_end"]).backward()
        optim.step()
    assert gap() < 0.05, gap()


@pytest.mark.parametrize("end", ["anchored", "last_step"])
def test_a_horizon_regresses_each_agent_on_its_window_credit_plus_its_own_value_beyond(end):
    """horizon n: target_i(t) = credit_i(t) - credit_i(t + n) + Q_i(o_{t+n}, a_{t+n}) where the
    episode has a step t + n, the whole-path credit_i(t) where it has not."""
    batch = episodes(SPEAKER_LISTENER, 4, 6, seed=7, lengths=[6, 2, 4, 5])
    mask = batch["collector", "mask"]
    full = qpd_loss(SPEAKER_LISTENER, 3, end=end)
    credit = full.decompose(batch)
    agents = agent_networks(SPEAKER_LISTENER, 3)
    with torch.no_grad():
        values = agents(batch.clone())
    groups = list(SPEAKER_LISTENER)
    chosen = torch.cat([(values[g, "action_value"] * batch[g, "action"]).sum(-1) for g in groups], -1)
    whole = torch.cat([credit[g, "attributed_value"] for g in groups], -1)
    for n in (1, 3, 6):
        expected = whole.clone()
        for t in range(6 - n):
            on = mask[:, t + n].unsqueeze(-1)
            expected[:, t] = torch.where(on, whole[:, t] - whole[:, t + n] + chosen[:, t + n],
                                         whole[:, t])
        per_step = ((chosen - expected) ** 2).mean(-1)
        loss = qpd_loss(SPEAKER_LISTENER, 3, end=end, horizon=n)
        torch.testing.assert_close(loss(batch)["loss_agents"].detach(),
                                   per_step[mask].mean())
    # a horizon past every episode's end is the paper's whole path
    torch.testing.assert_close(qpd_loss(SPEAKER_LISTENER, 3, end=end, horizon=6)(batch)["loss_agents"],
                               full(batch)["loss_agents"])
    with pytest.raises(ValueError, match="horizon"):
        qpd_loss(SPEAKER_LISTENER, horizon=0)


def train_steps(seed: int, steps: int = 3) -> tuple[list, TensorDict]:
    loss = qpd_loss(SPEAKER_LISTENER, seed)
    updater = SoftUpdate(loss, eps=0.9)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    batch = episodes(SPEAKER_LISTENER, 3, 6, seed)
    values = []
    for _ in range(steps):
        out = loss(batch)
        optim.zero_grad()
        (out["loss_critic"] + out["loss_agents"]).backward()
        optim.step()
        updater.step()
        values.append(out.detach())
    return values, TensorDict.from_module(loss).clone()


def test_same_seed_same_training():
    (a, params_a), (b, params_b) = train_steps(0), train_steps(0)
    for x, y in zip(a, b, strict=True):
        assert (x == y).all()
    assert (params_a == params_b).all()
    (c, _) = train_steps(1)
    assert not (a[-1]["loss_critic"] == c[-1]["loss_critic"])


# ------------------------------------------------------------------ bad input
def test_set_keys_refuses_unknown_names_and_keys_the_networks_do_not_use():
    loss = qpd_loss(SPEAKER_LISTENER)
    with pytest.raises(ValueError, match="not_a_key"):
        loss.set_keys(not_a_key="observation")
    with pytest.raises(ValueError, match="critic_network must read"):
        loss.set_keys(observation="obs")
    assert loss.tensor_keys.observation == "observation", "a refused set_keys changed a key"
    loss.set_keys(reward="team_reward", mask="valid")
    assert loss.tensor_keys.reward == "team_reward" and loss.tensor_keys.mask == "valid"


def test_bad_networks_and_settings_are_refused():
    groups = {"agents": (2, 3, 2)}
    critic = make_qpd_critic({"agents": (2, 5)}, num_cells=8)
    agents = agent_networks(groups)
    with pytest.raises(ValueError, match="critic_network must read"):
        QPDLoss(agents, TensorDictModule(lambda o, a, s: s, [("agents", "observation"),
                ("agents", "action"), "state"], ["state_action_value"]), groups=["agents"])
    two = make_qpd_critic({"agents": (2, 5), "other": (1, 5)}, num_cells=8)
    with pytest.raises(ValueError, match="agent_network must write"):
        QPDLoss(agents, two, groups=["agents", "other"])
    with pytest.raises(ValueError, match="gamma"):
        QPDLoss(agents, critic, groups=["agents"], gamma=1.5)
    with pytest.raises(ValueError, match="method"):
        QPDLoss(agents, critic, groups=["agents"], method="simpson")
    with pytest.raises(ValueError, match="groups"):
        QPDLoss(agents, critic, groups="agents")
    with pytest.raises(TypeError, match="critic_network"):
        QPDLoss(agents, nn.Linear(5, 1), groups=["agents"])
    with pytest.raises(ValueError, match="feature_dim"):
        make_qpd_critic({"agents": (2, 1)})


def test_bad_batches_are_refused():
    loss = qpd_loss(SPEAKER_LISTENER)
    batch = episodes(SPEAKER_LISTENER, 2, 4)
    with pytest.raises(ValueError, match=r"\[N, T\]"):
        loss(batch[:, 0])
    holes = batch.clone()
    holes["collector", "mask"] = torch.tensor([[True, False, True, True]] * 2)
    with pytest.raises(ValueError, match="prefix"):
        loss(holes)
    with pytest.raises(KeyError, match="mask"):
        loss(batch.exclude(("collector", "mask")))
    categorical = batch.clone()
    categorical["speaker"] = categorical["speaker"].exclude("action")
    categorical["speaker", "action"] = torch.zeros(2, 4, 1, dtype=torch.long)
    with pytest.raises(ValueError, match="one-hot"):
        loss(categorical)


# ------------------------------------------------------------------ shared loss contract
class TestQPDLossContract(LossContract):
    """The library's loss contract; "nested" puts the groups and the team reward under
    ``"nested"`` (nested group keys), with the same numbers as "flat"."""

    layouts = ("flat", "nested")

    def make_loss(self, layout):
        torch.manual_seed(0)
        prefix = ("nested",) if layout == "nested" else ()
        groups = {(*prefix, g): s for g, s in SPEAKER_LISTENER.items()}
        critic = make_qpd_critic({g: (n, o + a) for g, (n, o, a) in groups.items()}, num_cells=8)
        loss = QPDLoss(agent_networks(groups), critic, groups=list(groups), gamma=0.9)
        if prefix:
            loss.set_keys(reward=("nested", "reward"), terminated=("nested", "terminated"))
        return loss

    def make_batch(self, layout):
        batch = episodes(SPEAKER_LISTENER, 3, 5)
        if layout == "flat":
            return batch
        out = TensorDict(nested=batch.exclude("next", "collector"),
                         next=TensorDict(nested=batch["next"], batch_size=[3, 5]),
                         collector=batch["collector"], batch_size=[3, 5])
        return out


def test_critic_channels_ignore_the_agents_order_and_check_shapes():
    torch.manual_seed(0)
    critic = make_qpd_critic({"agents": (3, 4 + 2), "other": (1, 2 + 3)}, num_cells=8)
    batch = episodes({"agents": (3, 4, 2), "other": (1, 2, 3)}, 2, 3, lengths=[3, 3])
    q = critic(batch.clone())["state_action_value"]
    assert q.shape == (2, 3, 1)
    shuffled = batch.clone()
    shuffled["agents"] = batch["agents"][..., [2, 0, 1]]
    torch.testing.assert_close(critic(shuffled)["state_action_value"], q)
    wrong = batch.clone()
    wrong["agents"] = batch["agents"][..., :2]
    with pytest.raises(ValueError, match="3 agents"):
        critic(wrong)


def test_interaction_inputs_give_each_action_its_own_observation_weights():
    """With interaction_actions, moving from one action to another changes the encoder's input
    by the observation copied into the two actions' slots; bad settings are refused."""
    critic = MultiChannelCritic({"g": (2, 3 + 4)}, num_cells=8, interaction_actions={"g": 4})
    assert critic.encoders[0].in_features == 7 + 4 * 3
    obs = torch.randn(5, 2, 3)
    a = torch.eye(4)[torch.randint(4, (5, 2))]
    out = critic(obs, a)
    assert out.shape == (5, 1)
    plain = MultiChannelCritic({"g": (2, 7)}, num_cells=8)
    with torch.no_grad():  # the same first-layer weights on [o, a], zero on the products
        plain.encoders[0].weight.copy_(critic.encoders[0].weight[:, :7])
        for name in ("bias",):
            getattr(plain.encoders[0], name).copy_(getattr(critic.encoders[0], name))
        plain.channels.load_state_dict(critic.channels.state_dict())
        plain.head.load_state_dict(critic.head.state_dict())
        critic.encoders[0].weight[:, 7:] = 0
    torch.testing.assert_close(critic(obs, a), plain(obs, a))
    with torch.no_grad():
        critic.encoders[0].weight[:, 7:] = 1.0
    assert not torch.allclose(critic(obs, a), plain(obs, a))
    for bad, match in [({"h": 4}, "not in groups"), ({"g": 7}, "number of actions"),
                       ({"g": True}, "number of actions")]:
        with pytest.raises(ValueError, match=match):
            MultiChannelCritic({"g": (2, 7)}, interaction_actions=bad)
    with pytest.raises(ValueError, match="interactions of 4 actions"):
        critic(torch.randn(5, 2, 4), torch.eye(3)[torch.randint(3, (5, 2))])
