"""N D2RL networks stacked into one module: weights (N, out, in), one batched matmul per layer.

Same architecture and numerics as :mod:`pipeline.train.networks` inside d3rlpy's
``DeterministicPolicy`` / ``ContinuousMeanQFunction`` (Sinha et al. 2020's
D2RL; paper §IV-A): layer i > 0 sees ``[h_{i-1}, x]``; each block is linear,
ReLU, batch norm, dropout (d3rlpy's VectorEncoder order); a linear head
follows (the actor's tanh and the critic's identity are the caller's).

Member n of the stack is an independent network: its own weights, its own
batch-norm statistics over its own batch (``x[n]``), its own dropout mask
(``masks[n]``, drawn by the caller from the run's own generator).

Why these kernels: ``torch.baddbmm`` of one member gives the same bits as
``nn.Linear`` (both reach the same sgemm), and batch norm runs the native
kernel on a (B, N * H) view, which normalises each of the N * H channels
over the B rows exactly as d3rlpy's (B, H) ``BatchNorm1d`` does. That keeps
the stacked networks close to d3rlpy bit for bit, and a member's numbers
independent of how many others share the stack.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

BN_EPS = 1e-5  # nn.BatchNorm1d defaults, as pipeline.train.networks builds them
BN_MOMENTUM = 0.1

Block = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None], torch.Tensor]


def relu_bn_dropout(
    pre: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor,
    running_mean: torch.Tensor,
    running_var: torch.Tensor,
    mask: torch.Tensor | None,
) -> torch.Tensor:
    """ReLU, training-mode batch norm over dim 1 (updating the running statistics), dropout; in ``pre``'s dtype.

    The same mathematics as the native kernels of :meth:`StackedD2RL.forward`
    in plain tensor operations, written for ``torch.compile`` to fuse
    (``StackedConfig.compile``): not bit-equal to them.
    """
    h = torch.relu(pre).float()
    mean = h.mean(1, keepdim=True)
    centred = h - mean
    var = (centred * centred).mean(1, keepdim=True)
    y = centred * torch.rsqrt(var + BN_EPS) * weight.unsqueeze(1) + bias.unsqueeze(1)
    with torch.no_grad():
        rows = h.shape[1]
        running_mean.mul_(1 - BN_MOMENTUM).add_(BN_MOMENTUM * mean.squeeze(1))
        running_var.mul_(1 - BN_MOMENTUM).add_((BN_MOMENTUM * rows / (rows - 1)) * var.squeeze(1))
    if mask is not None:
        y = y * mask
    return y.to(pre.dtype)


class StackedD2RL(nn.Module):  # type: ignore[misc]
    """``n_runs * n_members`` D2RL trunks with linear heads (member m of run r is index r * n_members + m).

    Weights are stored (N, in, out), the transpose of ``nn.Linear.weight``:
    ``baddbmm(b, x, W)`` gives the same bits as ``F.linear`` (forward and
    backward), and its weight gradient comes out in that layout, where a
    (N, out, in) weight cost a transposing copy per layer and step (25% of
    the backward of a (18, 256, 340) layer).

    Parameters start at zero: they are always filled from d3rlpy-built
    networks (:mod:`pipeline.train.stacked.bridge`), so initialisation stays d3rlpy's.
    """

    def __init__(
        self,
        n_runs: int,
        n_members: int,
        in_size: int,
        out_size: int,
        hidden_units: int,
        n_layers: int,
        batch_norm: bool,
        dropout: float,
    ):
        super().__init__()
        n = n_runs * n_members
        self.n_runs, self.n_members, self.n_layers = n_runs, n_members, n_layers
        self.hidden_units, self.batch_norm, self.dropout = hidden_units, batch_norm, dropout
        self.weights = nn.ParameterList(
            [nn.Parameter(torch.zeros(n, in_size if i == 0 else hidden_units + in_size, hidden_units)) for i in range(n_layers)]
        )
        self.biases = nn.ParameterList([nn.Parameter(torch.zeros(n, hidden_units)) for _ in range(n_layers)])
        if batch_norm:
            self.bn_weights = nn.ParameterList([nn.Parameter(torch.ones(n, hidden_units)) for _ in range(n_layers)])
            self.bn_biases = nn.ParameterList([nn.Parameter(torch.zeros(n, hidden_units)) for _ in range(n_layers)])
            for i in range(n_layers):
                self.register_buffer(f"bn_mean_{i}", torch.zeros(n, hidden_units))
                self.register_buffer(f"bn_var_{i}", torch.ones(n, hidden_units))
            # nn.BatchNorm1d's num_batches_tracked: every member normalises the same batches.
            self.register_buffer("bn_batches", torch.zeros((), dtype=torch.long))
        self.head_weight = nn.Parameter(torch.zeros(n, hidden_units, out_size))
        self.head_bias = nn.Parameter(torch.zeros(n, out_size))
        # A compiled relu_bn_dropout for training-mode blocks with batch norm, or None: native kernels.
        self.fused_block: Block | None = None

    def bn_stats(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Layer i's running mean and variance, (N, hidden)."""
        return self.get_buffer(f"bn_mean_{i}"), self.get_buffer(f"bn_var_{i}")

    def _pick(self, t: torch.Tensor, member: int | None) -> torch.Tensor:
        # One member of every run: (R * M, ...) -> (R, ...).
        return t if member is None else t.view(self.n_runs, self.n_members, *t.shape[1:])[:, member]

    def forward(
        self,
        x: torch.Tensor,
        masks: torch.Tensor | None = None,
        member: int | None = None,
        detach: bool = False,
    ) -> torch.Tensor:
        """(N, B, in) -> (N, B, out) in fp32, N = all members, or one ``member`` of each run (N = runs).

        Under bf16 autocast, pass ``x`` and ``masks`` in bf16: the activations
        stay bf16 from layer to layer (batch norm keeps fp32 statistics and
        affine parameters), as autocast networks usually run; only the head's
        output is cast back to fp32. ``masks``: (N, n_layers, B, hidden)
        dropout multipliers (0 or 1/(1-p)), used in train mode only. ``detach``: no gradient to this module's
        parameters (the critic inside the actor loss). Train mode with
        batch norm updates the running statistics, so it needs all members.
        """
        if member is not None and self.training and self.batch_norm:
            raise ValueError("batch-norm statistics can only be updated for the whole stack")

        def param(t: torch.Tensor) -> torch.Tensor:
            t = self._pick(t, member)
            return t.detach() if detach else t

        fused = self.fused_block if self.training and self.batch_norm and member is None else None
        h = x
        for i in range(self.n_layers):
            inp = x if i == 0 else torch.cat([h, x], dim=2)
            pre = torch.baddbmm(param(self.biases[i]).unsqueeze(1), inp, param(self.weights[i]))
            if fused is not None:
                mask = masks[:, i] if masks is not None else None
                h = fused(pre, param(self.bn_weights[i]), param(self.bn_biases[i]), *self.bn_stats(i), mask)
                if i == 0:
                    self.get_buffer("bn_batches").add_(1)
                continue
            h = torch.relu(pre)
            if self.batch_norm:
                h = self._batch_norm(i, h, param(self.bn_weights[i]), param(self.bn_biases[i]), member)
            if self.training and masks is not None:
                h = h * masks[:, i]
        weight, bias = param(self.head_weight), param(self.head_bias)
        if weight.shape[2] == 1 and h.dtype == torch.float32:
            # A (B, H) x (H, 1) product: nn.Linear's addmm takes another BLAS path than baddbmm
            # there (1e-7 apart); per member it is d3rlpy's own call, and only N small products.
            return torch.stack([F.linear(h[n], weight[n].mT, bias[n]) for n in range(h.shape[0])]).float()
        return torch.baddbmm(bias.unsqueeze(1), h, weight).float()

    def _batch_norm(self, i: int, h: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, member: int | None) -> torch.Tensor:
        n, b, u = h.shape
        mean, var = (self._pick(s, member) for s in self.bn_stats(i))
        # Channels (n, u) over rows b: the native kernel, as d3rlpy's BatchNorm1d on (B, H).
        flat = h.transpose(0, 1).reshape(b, n * u)
        y = F.batch_norm(
            flat,
            mean.reshape(-1) if member is not None else mean.view(-1),
            var.reshape(-1) if member is not None else var.view(-1),
            weight.reshape(-1),
            bias.reshape(-1),
            training=self.training,
            momentum=BN_MOMENTUM,
            eps=BN_EPS,
        )
        if self.training and i == 0:
            self.get_buffer("bn_batches").add_(1)
        return y.view(b, n, u).transpose(0, 1)
