"""An exponential moving average of a model's weights, for `train.ema_decay`.

A 10-epoch CPU run ends while the learning rate is still large enough for the planner's mode choice to flip from
epoch to epoch (the validation PDM score moves by several points between neighbouring epochs); the average of the
last few hundred steps' weights is a calmer model to validate, keep as `best.pt` and deploy. Floating-point
parameters and buffers (BatchNorm's running statistics, anchors) are averaged; integer buffers (BatchNorm's batch
counter) are copied. The decay is warmed up as min(decay, (1 + n) / (10 + n)) after n updates, so that the first
steps' random weights do not linger in the average.
"""

from __future__ import annotations

import contextlib
from typing import Iterator, Mapping

import torch
from torch import nn


class WeightAverage:
    """The running average of ``module``'s state dict; ``update`` after every optimizer step."""

    def __init__(self, module: nn.Module, decay: float, updates: int = 0,
                 state: Mapping[str, torch.Tensor] | None = None):
        if not 0.0 < decay < 1.0:
            raise ValueError(f"weight average decay must lie in (0, 1), got {decay!r}")
        self.decay = float(decay)
        self.updates = int(updates)
        source = state if state is not None else module.state_dict()
        self.state = {name: value.detach().clone() for name, value in source.items()}

    def current_decay(self) -> float:
        return min(self.decay, (1.0 + self.updates) / (10.0 + self.updates))

    @torch.no_grad()
    def update(self, module: nn.Module) -> None:
        weight = 1.0 - self.current_decay()
        for name, value in module.state_dict().items():
            average = self.state[name]
            if average.is_floating_point():
                average.lerp_(value.detach().to(average.dtype), weight)
            else:
                average.copy_(value)
        self.updates += 1

    @contextlib.contextmanager
    def applied(self, module: nn.Module) -> Iterator[None]:
        """``module`` carries the averaged weights inside the block and its own weights again after it."""
        own = {name: value.detach().clone() for name, value in module.state_dict().items()}
        module.load_state_dict(self.state)
        try:
            yield
        finally:
            module.load_state_dict(own)
