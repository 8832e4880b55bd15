"""Checkpoint state of an object made of parts that each have their own state dict."""

from __future__ import annotations

from typing import ClassVar

__all__ = ["PartsState"]


class PartsState:
    """``state_dict`` and ``load_state_dict`` from the parts an object names.

    ``state_parts`` maps each entry of the state to the attribute that holds the part: anything
    with ``state_dict`` and ``load_state_dict`` (a module, an optimiser, a loss, another
    ``PartsState``). ``state_counters`` names int attributes stored as they are (update counts).
    The entries keep the order they are declared in.

    Examples:
        >>> import torch
        >>> class Learner(PartsState):
        ...     state_parts = {"net": "net", "optimizer": "optimizer"}
        ...     state_counters = ("num_updates",)
        ...     def __init__(self):
        ...         self.net = torch.nn.Linear(2, 1)
        ...         self.optimizer = torch.optim.SGD(self.net.parameters(), lr=0.1)
        ...         self.num_updates = 0
        >>> a, b = Learner(), Learner()
        >>> a.num_updates = 3
        >>> list(a.state_dict())
        ['net', 'optimizer', 'num_updates']
        >>> b.load_state_dict(a.state_dict())
        >>> b.num_updates, torch.equal(a.net.weight, b.net.weight)
        (3, True)
    """

    state_parts: ClassVar[dict[str, str]] = {}
    state_counters: ClassVar[tuple[str, ...]] = ()

    def state_dict(self) -> dict:
        state = {key: getattr(self, part).state_dict() for key, part in self.state_parts.items()}
        state.update({name: getattr(self, name) for name in self.state_counters})
        return state

    def load_state_dict(self, state: dict) -> None:
        for key, part in self.state_parts.items():
            getattr(self, part).load_state_dict(state[key])
        for name in self.state_counters:
            setattr(self, name, int(state[name]))
