"""Contract tests shared by every transform and every loss of the library.

In the spirit of TorchRL's own transform tests (each transform's specs are checked on a single
env, on SerialEnv and ParallelEnv with the transform inside and outside the batched env, inside
a Compose and on a replay buffer), a component's test class says how to build the component and
its data for each key layout and inherits the checks:

* transforms: :class:`TransformContract` (construction) with the mixins that apply,
  :class:`EnvTransformContract` (inside envs), :class:`CarriedStateContract` (entries carried
  across steps and partial resets), :class:`ReplayBufferTransformContract` (``forward`` on stored
  transitions), :class:`EnvOnlyContract` and :class:`ReplayBufferOnlyContract` (the clear refusal
  of the other use);
* losses: :class:`LossContract`.

The bases are not named ``Test*``: pytest collects their checks only through the subclasses, and
:func:`parametrize_layouts` (called from the test module's ``pytest_generate_tests``) runs each
check once per layout the subclass lists.

Key layouts:

* ``"flat"``: the component's keys at the root (``"observation"``, ``("next", "reward")``);
* ``"nested"``: the keys under a sub-tensordict of the env's batch shape
  (``("nested", "observation")``);
* ``"grouped"``: per-agent data, a group sub-tensordict of batch ``[*B, n_agents]`` next to
  shared done flags at the root, as TorchRL's multi-agent envs lay it out.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable, Sequence
from functools import partial

import pytest
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement
from torchrl.envs import (
    Compose,
    EnvBase,
    ParallelEnv,
    RenameTransform,
    SerialEnv,
    Transform,
    TransformedEnv,
)
from torchrl.envs.utils import check_env_specs, step_mdp
from torchrl.objectives import LossModule

LAYOUTS = ("flat", "nested", "grouped")
# Forked ParallelEnv workers start in a fraction of a second where spawned ones re-import torch
# and torchrl (seconds each); every env here is pure torch on CPU, so forking is safe.
MP_START_METHOD = "fork"


def parametrize_layouts(metafunc) -> None:
    """Run a contract check once per layout of its class (call from ``pytest_generate_tests``).

    A check that compares a layout with ``"flat"`` (marked ``against_flat``) runs on the others.
    """
    if "layout" in metafunc.fixturenames and metafunc.cls is not None:
        layouts = list(metafunc.cls.layouts)
        if getattr(metafunc.function, "against_flat", False):
            layouts.remove("flat")
        metafunc.parametrize("layout", layouts)


def against_flat(check):
    """Mark a layout check that compares the layout with ``"flat"``."""
    check.against_flat = True
    return check


# ---------------------------------------------------------------- helpers
def as_tuple(key: NestedKey) -> tuple[str, ...]:
    key = unravel_key(key)
    return (key,) if isinstance(key, str) else key


def nested_under(key: NestedKey, prefix: str = "nested") -> NestedKey:
    """``key`` moved into the sub-tensordict ``prefix``: ``"obs"`` -> ``("nested", "obs")``."""
    return unravel_key((prefix, *as_tuple(key)))


def nest_env(
    env: EnvBase, keys: Sequence[NestedKey], prefix: str = "nested", *, copy: bool = False
) -> TransformedEnv:
    """``env`` with the observation or reward entries ``keys`` moved under ``prefix`` (copied there,
    with ``copy``, for envs that read their observation back as their state)."""
    keys = list(keys)
    return TransformedEnv(
        env, RenameTransform(keys, [nested_under(k, prefix) for k in keys], create_copy=copy)
    )


def with_transform(env: EnvBase, transform: Transform) -> TransformedEnv:
    """``env`` with ``transform`` appended (to its own transforms if it already has some)."""
    if isinstance(env, TransformedEnv):
        env.append_transform(transform)
        return env
    return TransformedEnv(env, transform)


def without_next(key: NestedKey) -> NestedKey:
    parts = as_tuple(key)
    return unravel_key(parts[1:]) if parts[0] == "next" and len(parts) > 1 else unravel_key(key)


def declared(key: NestedKey, out_keys: Sequence[NestedKey]) -> bool:
    """Whether ``key`` is, or lies under, one of ``out_keys``.

    An env transform's out key names its entry at the root and under ``"next"``; one that starts
    with ``"next"`` (a replay-buffer transform's full key, as TorchRL's ``Reward2GoTransform``
    takes) names that entry alone.
    """
    candidates = (as_tuple(key), as_tuple(without_next(key)))
    return any(p[: len(as_tuple(k))] == as_tuple(k) for k in out_keys for p in candidates)


def assert_entries_equal(
    before: TensorDictBase, after: TensorDictBase, skip: Callable[[NestedKey], bool], what: str
) -> None:
    """Every leaf of ``before`` that ``skip`` does not exempt is in ``after``, unchanged."""
    for key in before.keys(True, True):
        if skip(key):
            continue
        assert key in after.keys(True, True), f"{what} removed the entry {key!r}"
        assert_identical(
            after.get(key), before.get(key), f"{what} changed the entry {key!r}", equal_nan=True
        )


def assert_identical(
    actual: torch.Tensor, expected: torch.Tensor, what: str, equal_nan: bool = False
) -> None:
    """``actual`` equals ``expected`` to the bit; a failure's message starts with ``what``."""
    torch.testing.assert_close(
        actual, expected, rtol=0, atol=0, equal_nan=equal_nan, msg=lambda m: f"{what}: {m}"
    )


def input_policy(env: EnvBase, state_keys: Sequence[NestedKey], seed: int = 0):
    """A policy for rollouts: a random action and, for each of ``state_keys``, a random value of its
    state spec, i.e. what a (high-level) policy writes before the step (a goal)."""
    gen = torch.Generator().manual_seed(seed)
    specs = {key: env.full_state_spec[key] for key in state_keys}

    def policy(td: TensorDictBase) -> TensorDictBase:
        td.update(env.full_action_spec.rand())
        for key, spec in specs.items():
            value = spec.zero()
            td.set(key, (torch.randn(value.shape, generator=gen) * 2).to(value.dtype))
        return td

    return policy


def partial_reset_masks(env: EnvBase) -> TensorDictBase:
    """Reset masks, for every reset key of ``env``, that reset batch element 0 only."""
    masks = env.full_done_spec.zero().select()
    for reset_key in env.reset_keys:
        prefix = as_tuple(reset_key)[:-1]
        done_spec = env.full_done_spec[unravel_key((*prefix, "done"))]
        mask = torch.zeros(done_spec.shape, dtype=torch.bool)
        mask[0] = True
        masks.set(reset_key, mask)
    return masks


# ---------------------------------------------------------------- transforms
class TransformContract:
    """What every transform provides to the contract checks, and the checks of its constructor.

    A subclass says how to build, for each layout in ``layouts``:

    * :meth:`make_env`: the base env the transform is appended to (it may already hold helper
      transforms, e.g. a primer providing an entry the transform reads);
    * :meth:`make_transform`: the transform, with the keys of that layout (keyword overrides
      replace constructor arguments);
    * :meth:`outputs`: the entries the transform computes (full keys, e.g. ``("next", "goal")``);

    and lists the constructor arguments whose malformed values must be refused
    (:meth:`malformed_keys`).

    Class attributes:
        layouts: the key layouts that apply (a subset of :data:`LAYOUTS`).
        state_keys: per layout, the entries the policy writes before a step and the transform
            reads (a goal); :func:`input_policy` fills them in rollouts.
        rollout_steps: the length of the rollouts the data comes from.
    """

    layouts: tuple[str, ...] = LAYOUTS
    state_keys: dict[str, list[NestedKey]] = {}
    rollout_steps: int = 4

    def make_env(self, layout: str, batch_size: Sequence[int] = ()) -> EnvBase:
        raise NotImplementedError

    def make_transform(self, layout: str, **overrides) -> Transform:
        raise NotImplementedError

    def outputs(self, layout: str) -> list[NestedKey]:
        raise NotImplementedError

    def malformed_keys(self) -> dict[str, object]:
        """``{constructor argument: a value that is not a NestedKey}``."""
        raise NotImplementedError

    # ------------------------------------------------------------ shared plumbing
    def transformed_env(
        self, layout: str, batch_size: Sequence[int] = (), **overrides
    ) -> TransformedEnv:
        return with_transform(
            self.make_env(layout, batch_size), self.make_transform(layout, **overrides)
        )

    def policy(self, env: EnvBase, layout: str):
        return input_policy(env, self.state_keys.get(layout, []))

    def rollout(self, layout: str) -> TensorDictBase:
        torch.manual_seed(0)
        env = self.transformed_env(layout)
        env.set_seed(0)
        return env.rollout(self.rollout_steps, self.policy(env, layout), break_when_any_done=False)

    def test_malformed_key_refused(self):
        for argument, value in self.malformed_keys().items():
            with pytest.raises((TypeError, ValueError), match=argument):
                self.make_transform("flat", **{argument: value})


def check_specs(env: EnvBase) -> None:
    """``check_env_specs``, then close the env (batched envs hold workers)."""
    try:
        check_env_specs(env, seed=0)
    finally:
        if not env.is_closed:
            env.close()


class EnvTransformContract(TransformContract):
    """A transform that runs inside envs: specs hold on single, batched, serial and parallel envs.

    Class attributes:
        parallel_layout: the one layout tried on ParallelEnv (its workers are slow to start).
    """

    parallel_layout: str = "flat"

    def missing_key(self, layout: str) -> dict[str, NestedKey]:
        """``{constructor argument: a key the env of this layout lacks}`` (``{}``: no argument
        names an entry of the env)."""
        raise NotImplementedError

    def test_single_env(self, layout):
        check_specs(self.transformed_env(layout))

    def test_batched_env(self, layout):
        check_specs(self.transformed_env(layout, batch_size=[3]))

    def test_inside_compose(self, layout):
        transform = self.make_transform(layout)
        env = with_transform(self.make_env(layout), Compose(transform))
        assert transform.parent is not None
        check_specs(env)

    def test_serial_env_inside(self, layout):
        check_specs(SerialEnv(2, partial(self.transformed_env, layout)))

    def test_serial_env_outside(self, layout):
        check_specs(
            TransformedEnv(
                SerialEnv(2, partial(self.make_env, layout)), self.make_transform(layout)
            )
        )

    def test_parallel_env_inside(self):
        check_specs(
            ParallelEnv(
                2,
                partial(self.transformed_env, self.parallel_layout),
                mp_start_method=MP_START_METHOD,
            )
        )

    def test_parallel_env_outside(self):
        layout = self.parallel_layout
        base = ParallelEnv(2, partial(self.make_env, layout), mp_start_method=MP_START_METHOD)
        check_specs(TransformedEnv(base, self.make_transform(layout)))

    def test_step_leaves_root_untouched(self, layout):
        """``env.step`` adds ``"next"``; the transform changes nothing at the root."""
        env = self.transformed_env(layout, batch_size=[2])
        env.set_seed(0)
        td = self.policy(env, layout)(env.reset())
        before = td.clone()
        env.step(td)
        assert_entries_equal(before, td, lambda key: as_tuple(key)[0] == "next", "env.step")

    def test_missing_key_refused(self, layout):
        """A key the env does not have fails when the specs are built, naming the key."""
        missing = self.missing_key(layout)
        if not missing:
            pytest.skip(f"no argument of {type(self).__name__} names an entry of the env")
        ((argument, key),) = missing.items()
        with pytest.raises(ValueError, match=re.escape(repr(key))):
            env = self.transformed_env(layout, **{argument: key})
            env.observation_spec  # noqa: B018 (building the specs is the check)


class CarriedStateContract(EnvTransformContract):
    """A transform that carries entries across steps resets them through the reset mask.

    Class attributes:
        carried_keys: per layout, the carried entries; after a reset of batch element 0 alone,
            element 0 holds the values of a fresh reset and element 1 the values it had.
    """

    carried_keys: dict[str, list[NestedKey]] = {}

    def test_partial_reset_keeps_carried_entries(self, layout):
        env = self.transformed_env(layout, batch_size=[2])
        env.set_seed(0)
        fresh = env.reset()
        policy = self.policy(env, layout)
        td = fresh.clone()
        for _ in range(2):
            td = step_mdp(env.step(policy(td)))
        td.update(partial_reset_masks(env))
        before = td.clone()  # env.reset updates its input in place
        out = env.reset(td)
        for key in self.carried_keys[layout]:
            assert_identical(
                out.get(key)[1],
                before.get(key)[1],
                f"partial reset changed {key!r} of the env not reset",
            )
            assert_identical(
                out.get(key)[0], fresh.get(key)[0], f"partial reset did not reset {key!r}"
            )
            assert not torch.equal(before.get(key)[0], fresh.get(key)[0]), (
                f"{key!r} of the env reset never left its reset value: the check would be vacuous"
            )


class ReplayBufferTransformContract(TransformContract):
    """A transform whose ``forward`` works on stored transitions (a ReplayBuffer transform)."""

    def make_transitions(self, layout: str) -> TensorDictBase:
        """Stored transitions with the outputs filled in; by default a rollout of the env."""
        return self.rollout(layout)

    def expected_outputs(self, layout: str, transitions: TensorDictBase) -> TensorDictBase:
        """What a replay-buffer sample must hold: by default what the env wrote."""
        return transitions

    def computed_only(self, layout: str, transform: Transform) -> list[NestedKey]:
        """The outputs that are not inputs too (a relabelled goal is both): not stored."""
        inputs = [unravel_key(k) for k in transform.in_keys]
        return [k for k in self.outputs(layout) if unravel_key(k) not in inputs]

    def test_forward_touches_only_declared_outputs(self, layout):
        """``forward`` writes its outputs, declared in ``out_keys``, and changes no other entry."""
        transform = self.make_transform(layout)
        data = self.make_transitions(layout).exclude(*self.computed_only(layout, transform))
        before = data.clone()
        out = transform(data)
        for key in self.outputs(layout):
            assert key in out.keys(True, True), f"forward did not write {key!r}"
        added = [k for k in out.keys(True, True) if k not in before.keys(True, True)]
        undeclared = [k for k in added if not declared(k, transform.out_keys)]
        assert not undeclared, f"forward wrote {undeclared}, not in out_keys {transform.out_keys}"
        assert_entries_equal(before, out, lambda key: declared(key, transform.out_keys), "forward")

    def test_replay_buffer_transform(self, layout):
        """As a ReplayBuffer transform it computes on samples what it computes in the env."""
        data = self.make_transitions(layout).reshape(-1)
        expected = self.expected_outputs(layout, data.clone())
        transform = self.make_transform(layout)
        stored = data.exclude(*self.computed_only(layout, transform))
        rb = ReplayBuffer(
            storage=LazyTensorStorage(len(stored)),
            sampler=SamplerWithoutReplacement(shuffle=False),
            batch_size=len(stored),
            transform=transform,
        )
        rb.extend(stored)
        sample = rb.sample()
        for key in self.outputs(layout):
            torch.testing.assert_close(
                sample.get(key),
                expected.get(key),
                msg=lambda m, key=key: f"{key!r} on a replay-buffer sample: {m}",
            )


class EnvOnlyContract(TransformContract):
    """An env-only transform's ``forward`` fails clearly rather than returning its input."""

    def test_forward_refused(self):
        data = self.rollout("flat")
        with pytest.raises((RuntimeError, NotImplementedError)):
            self.make_transform("flat")(data)


class ReplayBufferOnlyContract(ReplayBufferTransformContract):
    """A replay-buffer-only transform refuses to run inside an env, clearly."""

    def test_refused_in_env(self):
        env = with_transform(self.make_env("flat"), self.make_transform("flat"))
        with pytest.raises((RuntimeError, NotImplementedError)):
            env.rollout(2)

    def expected_outputs(self, layout: str, transitions: TensorDictBase) -> TensorDictBase:
        # No env computes them: a fresh transform's forward on the same data is the reference.
        return self.make_transform(layout)(transitions)


# ---------------------------------------------------------------- losses
def declaring_class(cls: type, name: str) -> type:
    """The most derived class of ``cls``'s MRO that declares the dataclass field ``name``."""
    return next(c for c in cls.__mro__ if name in c.__dict__.get("__annotations__", {}))


class LossContract:
    """The checks every loss module of the library passes.

    A subclass builds, for each layout in ``layouts``, the loss (:meth:`make_loss`, its keys set
    through the constructor or ``set_keys``) and a small hand-made batch (:meth:`make_batch`). The
    batches of all layouts hold the same numbers and the losses the same weights, so the loss
    values agree across layouts.

    Class attributes:
        layouts: the key layouts that apply (a subset of :data:`LAYOUTS`).
        in_place_keys: per layout, entries the loss writes into its input on purpose (TorchRL's
            ``priority`` for prioritised replay); the input must not change otherwise.
    """

    layouts: tuple[str, ...] = LAYOUTS
    in_place_keys: dict[str, list[NestedKey]] = {}

    def make_loss(self, layout: str) -> LossModule:
        raise NotImplementedError

    def make_batch(self, layout: str) -> TensorDictBase:
        raise NotImplementedError

    def trained_parameters(self, loss: LossModule) -> list[torch.nn.Parameter]:
        """The parameters the loss must send gradients to; by default every trainable one."""
        return [p for p in loss.parameters() if p.requires_grad]

    # ------------------------------------------------------------ keys
    def test_is_a_loss_module(self):
        assert isinstance(self.make_loss("flat"), LossModule)

    def test_accepted_keys_documented(self):
        """Each key the library adds is documented in its ``_AcceptedKeys`` docstring, as in TorchRL
        (the keys of a TorchRL parent loss are TorchRL's to document)."""
        keys = self.make_loss("flat").tensor_keys
        assert dataclasses.is_dataclass(keys), "tensor_keys must be the _AcceptedKeys dataclass"
        undocumented = []
        for field in dataclasses.fields(keys):
            owner = declaring_class(type(keys), field.name)
            if owner.__module__.split(".")[0] == "torchrl":
                continue
            doc = owner.__doc__ or ""
            if "Attributes:" not in doc or f"{field.name} (" not in doc:
                undocumented.append(f"{owner.__qualname__}.{field.name}")
        assert not undocumented, (
            f"keys missing from the Attributes: of their docstring: {undocumented}"
        )

    def test_set_keys_refuses_unknown_names(self):
        loss = self.make_loss("flat")
        with pytest.raises(ValueError, match="not_a_key"):
            loss.set_keys(not_a_key="observation")

    # ------------------------------------------------------------ forward
    def _forward(self, layout: str):
        torch.manual_seed(0)
        loss = self.make_loss(layout)
        return loss, loss(self.make_batch(layout))

    def test_outputs(self, layout):
        """The output's ``loss_*`` entries are the declared ones (diagnostics may follow them)."""
        loss, out = self._forward(layout)
        keys = [unravel_key(k) for k in out.keys(True, True)]
        losses = [k for k in keys if isinstance(k, str) and k.startswith("loss_")]
        assert losses, f"no loss_* entry in the output {keys}"
        declared_losses = [k for k in loss.out_keys if str(k).startswith("loss_")]
        assert sorted(losses) == sorted(declared_losses), (
            f"the output's loss terms {losses} are not the declared ones {declared_losses}"
        )

    def test_losses_are_finite_scalars_with_gradients(self, layout):
        loss, out = self._forward(layout)
        terms = {k: v for k, v in out.items() if isinstance(k, str) and k.startswith("loss_")}
        for name, value in terms.items():
            assert value.shape == (), f"{name} has shape {tuple(value.shape)}, expected a scalar"
            assert torch.isfinite(value), f"{name} is {value.item()}"
            assert value.requires_grad, f"{name} carries no gradient"
        sum(terms.values()).backward()
        params = self.trained_parameters(loss)
        assert params, "the loss has no trainable parameter"
        missing = [i for i, p in enumerate(params) if p.grad is None]
        assert not missing, f"{len(missing)} of {len(params)} trained parameters got no gradient"
        assert all(torch.isfinite(p.grad).all() for p in params), "non-finite gradient"
        total = math.fsum(p.grad.abs().sum().item() for p in params)
        assert total > 0, "every gradient is zero"

    def test_input_not_mutated(self, layout):
        torch.manual_seed(0)
        loss = self.make_loss(layout)
        batch = self.make_batch(layout)
        before = batch.clone()
        loss(batch)
        allowed = self.in_place_keys.get(layout, [])
        added = [k for k in batch.keys(True, True) if k not in before.keys(True, True)]
        added = [k for k in added if not declared(k, allowed)]
        assert not added, f"the loss wrote {added} into its input"
        assert_entries_equal(before, batch, lambda key: declared(key, allowed), "the loss")

    @against_flat
    def test_layout_gives_the_flat_values(self, layout):
        """The same numbers under nested or grouped keys give the same losses as at the root."""
        _, flat = self._forward("flat")
        _, other = self._forward(layout)
        for key in flat.keys():
            if isinstance(key, str) and key.startswith("loss_"):
                torch.testing.assert_close(
                    other.get(key),
                    flat.get(key),
                    msg=lambda m, key=key: f"{key} under {layout!r} keys: {m}",
                )
