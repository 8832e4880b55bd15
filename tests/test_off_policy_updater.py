"""OffPolicyUpdater: TD3's delayed actor and targets, the finite-loss refusal, and the compiled
step: the same numbers as eager, and no recompilation once both variants have run."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.objectives import TD3Loss

from torchrl_hrl.modules.networks import make_actor, make_critic
from torchrl_hrl.objectives.off_policy_updater import OffPolicyUpdater, compiled_graph_count


def td3_updater(seed: int = 0, policy_noise: float = 0.2, **kwargs) -> OffPolicyUpdater:
    torch.manual_seed(seed)
    spec = Bounded(-1.0, 1.0, shape=(2,))
    loss = TD3Loss(make_actor(["observation"], "action", spec, 3, num_cells=(16,)),
                   make_critic(["observation", "action"], 5, num_cells=(16,)), action_spec=spec,
                   policy_noise=policy_noise)
    return OffPolicyUpdater(loss, actor_lr=1e-2, critic_lr=1e-2, **kwargs)


def batches(n: int, seed: int = 1) -> list[TensorDict]:
    gen = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        nxt = TensorDict(observation=torch.randn(8, 3, generator=gen),
                         reward=torch.randn(8, 1, generator=gen),
                         done=torch.zeros(8, 1, dtype=torch.bool),
                         terminated=torch.zeros(8, 1, dtype=torch.bool), batch_size=[8])
        out.append(TensorDict(observation=torch.randn(8, 3, generator=gen),
                              action=torch.rand(8, 2, generator=gen) * 2 - 1, next=nxt,
                              batch_size=[8]))
    return out


def snapshot(updater: OffPolicyUpdater) -> dict[str, TensorDict]:
    loss = updater.loss
    return {"actor": loss.actor_network_params.clone(), "critic": loss.qvalue_network_params.clone(),
            "target": loss.target_qvalue_network_params.clone()}


def changed(before: TensorDict, after: TensorDict) -> bool:
    return not (before == after).all()


def test_the_actor_and_the_targets_move_every_policy_delay_updates():
    updater = td3_updater(policy_delay=2)
    for i, batch in enumerate(batches(4)):
        before = snapshot(updater)
        out = updater.step(batch)
        after = snapshot(updater)
        assert changed(before["critic"], after["critic"])
        actor_step = i % 2 == 0
        assert changed(before["actor"], after["actor"]) == actor_step
        assert changed(before["target"], after["target"]) == actor_step
        assert set(out.keys()) == ({"loss_actor", "loss_qvalue"} if actor_step else {"loss_qvalue"})
    assert updater.num_updates == 4


def test_a_non_finite_loss_is_refused_and_changes_nothing():
    updater = td3_updater()
    updater.step(batches(1)[0])
    bad = batches(1, seed=2)[0]
    bad["next", "reward"][0] = float("nan")
    before = snapshot(updater)
    optim_before = [s["exp_avg"].clone() for s in updater.critic_optim.state.values()]
    with pytest.raises(FloatingPointError, match="non-finite loss at update 1"):
        updater.step(bad)
    after = snapshot(updater)
    assert all(not changed(before[k], after[k]) for k in before)
    assert all(torch.equal(a, s["exp_avg"]) for a, s in
               zip(optim_before, updater.critic_optim.state.values(), strict=True))
    assert updater.num_updates == 1


def test_the_compiled_step_matches_eager_and_compiles_once():
    data = batches(8)
    # No target-policy noise: compiled code draws its random numbers from other streams.
    eager, compiled = td3_updater(policy_noise=0.0), td3_updater(policy_noise=0.0, compile=True)
    # Each variant (actor step, critic-only step) twice: the optimisers' first steps create
    # their state, and their second ones run the steady-state code.
    for batch in data[:4]:
        torch.testing.assert_close(compiled.step(batch.clone()), eager.step(batch.clone()))
    graphs = compiled_graph_count()
    assert graphs > 0
    for batch in data[4:]:
        torch.testing.assert_close(compiled.step(batch.clone()), eager.step(batch.clone()))
    assert compiled_graph_count() == graphs, "the compiled step recompiled during the run"
    torch.testing.assert_close(snapshot(compiled)["actor"], snapshot(eager)["actor"])


@pytest.mark.filterwarnings("ignore:cudagraphs=True without CUDA")
def test_the_cudagraph_step_keeps_its_gradients_in_place_and_matches_eager():
    # On CPU CudaGraphModule runs the steps as they are; what is checked is the discipline a
    # capture relies on: every gradient keeps its memory from update to update.
    # No target-policy noise: the two updaters would draw from one global stream in turn.
    eager = td3_updater(policy_noise=0.0)
    graphed = td3_updater(policy_noise=0.0, cudagraphs=True, cudagraph_warmup=2)
    params = graphed.actor_params + graphed.critic_params
    grads = []
    for i, batch in enumerate(batches(6)):
        torch.testing.assert_close(graphed.step(batch.clone()), eager.step(batch.clone()))
        if i == 1:  # from here on every parameter has been through a full update
            grads = [p.grad for p in params]
        elif i > 1:
            assert all(p.grad is g for p, g in zip(params, grads, strict=True))
    for key in ("actor", "critic", "target"):
        torch.testing.assert_close(snapshot(graphed)[key], snapshot(eager)[key])


@pytest.mark.filterwarnings("ignore:cudagraphs=True without CUDA")
def test_a_non_finite_loss_is_refused_under_cudagraphs_too():
    updater = td3_updater(cudagraphs=True)
    updater.step(batches(1)[0])
    bad = batches(1, seed=2)[0]
    bad["next", "reward"][0] = float("nan")
    before = snapshot(updater)
    with pytest.raises(FloatingPointError, match="non-finite loss at update 1"):
        updater.step(bad)
    assert all(not changed(before[k], snapshot(updater)[k]) for k in before)
    assert all(p.grad is None or not p.grad.any() for p in updater.critic_params)


def test_cudagraphs_without_cuda_say_the_steps_run_eagerly():
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.warns(UserWarning, match="cudagraphs=True without CUDA"):
        td3_updater(cudagraphs=True)


def test_cudagraph_warmup_must_be_positive():
    with pytest.raises(ValueError, match="cudagraph_warmup"):
        td3_updater(cudagraphs=True, cudagraph_warmup=0)
