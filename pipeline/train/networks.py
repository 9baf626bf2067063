"""D2RL actor and critic networks (Sinha et al. 2020) as a d3rlpy encoder factory.

The paper's TD3+BC uses D2RL networks: the input (the state, or the
state-action pair for the critic) is concatenated to the input of every
hidden layer; 4 x 256 ReLU layers with batch norm and 0.5 dropout. d3rlpy
2.8 has no such encoder, so :class:`D2RLEncoderFactory` (type ``d2rl``) is
registered with d3rlpy when this module is imported: ``model.d3`` files name
that type and ``d3rlpy.load_learnable`` needs it registered to rebuild them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from d3rlpy.models.encoders import EncoderFactory, register_encoder_factory
from d3rlpy.models.torch import Encoder, EncoderWithAction
from torch import nn


class Dropout(nn.Module):  # type: ignore[misc]
    """Inverted dropout, as ``nn.Dropout``, with the mask drawn by ``uniform_ + compare``.

    On CPU, torch's ``bernoulli_`` kernel behind ``nn.Dropout`` took 1.1 ms
    per 256 x 256 mask against 0.28 ms for ``rand_like(x) >= p`` here, and
    was 29% of a TD3+BC step of the paper network (benchmarks/train_speed.py).
    Same distribution: each unit kept with probability 1 - p, scaled 1/(1 - p).
    """

    def __init__(self, p: float):
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout probability must be in [0, 1), got {p}")
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = torch.rand_like(x) >= self.p
        return x * keep.to(x.dtype) * (1.0 / (1.0 - self.p))

    def extra_repr(self) -> str:
        return f"p={self.p}"


class _D2RLTrunk(nn.Module):  # type: ignore[misc]
    """Hidden layers where layer i > 0 sees ``[h_{i-1}, x]`` (D2RL dense input)."""

    def __init__(self, in_size: int, hidden_units: int, n_layers: int, batch_norm: bool, dropout: float | None):
        super().__init__()
        blocks = []
        for i in range(n_layers):
            # Same block order as d3rlpy's VectorEncoder: linear, activation, BN, dropout.
            layers: list[nn.Module] = [
                nn.Linear(in_size if i == 0 else hidden_units + in_size, hidden_units),
                nn.ReLU(),
            ]
            if batch_norm:
                layers.append(nn.BatchNorm1d(hidden_units))
            if dropout:
                layers.append(Dropout(dropout))
            blocks.append(nn.Sequential(*layers))
        self.blocks = nn.ModuleList(blocks)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.blocks[0](x)
        for block in self.blocks[1:]:
            h = block(torch.cat([h, x], dim=1))
        return h


class D2RLEncoder(Encoder):  # type: ignore[misc]
    """State(-goal) encoder of the actor: ``g || s`` -> features."""

    def __init__(self, observation_size: int, hidden_units: int, n_layers: int, batch_norm: bool, dropout: float | None):
        super().__init__()
        self.trunk = _D2RLTrunk(observation_size, hidden_units, n_layers, batch_norm, dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.trunk(x)


class D2RLEncoderWithAction(EncoderWithAction):  # type: ignore[misc]
    """State-action encoder of the critic: ``[g || s, a]`` is the dense input."""

    def __init__(
        self,
        observation_size: int,
        action_size: int,
        hidden_units: int,
        n_layers: int,
        batch_norm: bool,
        dropout: float | None,
    ):
        super().__init__()
        self.trunk = _D2RLTrunk(observation_size + action_size, hidden_units, n_layers, batch_norm, dropout)

    def forward(self, x: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.trunk(torch.cat([x, action], dim=1))


def _flat_size(observation_shape: Any) -> int:
    shape = (observation_shape,) if isinstance(observation_shape, int) else tuple(observation_shape)
    if len(shape) != 1:
        raise ValueError(f"D2RL needs a flat observation, got shape {shape}")
    return int(shape[0])


@dataclass()
class D2RLEncoderFactory(EncoderFactory):  # type: ignore[misc]
    """d3rlpy encoder factory (type ``d2rl``) for the paper's D2RL actor and critic."""

    hidden_units: int = 256
    n_layers: int = 4
    use_batch_norm: bool = True
    dropout_rate: float = 0.5  # 0: no dropout layers

    def create(self, observation_shape: Any) -> D2RLEncoder:
        return D2RLEncoder(_flat_size(observation_shape), self.hidden_units, self.n_layers, self.use_batch_norm, self._dropout)

    def create_with_action(
        self, observation_shape: Any, action_size: int, discrete_action: bool = False
    ) -> D2RLEncoderWithAction:
        if discrete_action:
            raise ValueError("D2RLEncoderFactory supports continuous actions only")
        return D2RLEncoderWithAction(
            _flat_size(observation_shape),
            action_size,
            self.hidden_units,
            self.n_layers,
            self.use_batch_norm,
            self._dropout,
        )

    @property
    def _dropout(self) -> float | None:
        return self.dropout_rate or None

    @staticmethod
    def get_type() -> str:
        return "d2rl"


def _register() -> None:
    # d3rlpy must know the type to deserialise model.d3; it asserts on a
    # second registration of the same name (e.g. this module run twice).
    try:
        register_encoder_factory(D2RLEncoderFactory)
    except AssertionError:
        pass


_register()
