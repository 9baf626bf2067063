"""Whether this machine's BLAS lets the stacked trainer match d3rlpy bit for bit (see tests/test_stacked.py)."""

from __future__ import annotations

from typing import Any

import pytest
import torch


def blas_matches_linear(batch_size: int) -> bool:
    """Do ``baddbmm`` of one member and ``nn.Linear`` give the same bits here, forward and both gradients,
    at every layer shape of the TINY actor (78 -> 16, 94 -> 16, head 16 -> 6) and critic (84, 100, head -> 1)?"""
    g = torch.Generator().manual_seed(0)
    for i, o in ((78, 16), (94, 16), (16, 6), (84, 16), (100, 16), (16, 1)):
        x, w, b = torch.randn(batch_size, i, generator=g), torch.randn(o, i, generator=g), torch.randn(o, generator=g)
        x1, w1 = x.clone().requires_grad_(), w.clone().requires_grad_()
        x2, w2 = x.clone().unsqueeze(0).requires_grad_(), w.t().clone().unsqueeze(0).requires_grad_()
        lin = torch.nn.functional.linear(x1, w1, b)
        bmm = torch.baddbmm(b.view(1, 1, -1), x2, w2)[0]
        (lin * lin).sum().backward()
        (bmm * bmm).sum().backward()
        assert x1.grad is not None and w1.grad is not None and x2.grad is not None and w2.grad is not None
        if not (torch.equal(lin, bmm) and torch.equal(w1.grad, w2.grad[0].t()) and torch.equal(x1.grad, x2.grad[0])):
            return False
    return True


def assert_same_or_close(got: Any, want: Any, exact: bool, rel: float = 1e-6) -> None:
    """``got == want`` where ``exact``; else the same structure with floats within ``rel`` (nested dicts/lists)."""
    if exact:
        assert got == want
    elif isinstance(want, dict):
        assert isinstance(got, dict) and got.keys() == want.keys()
        for k in want:
            assert_same_or_close(got[k], want[k], exact, rel)
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want)
        for g, w in zip(got, want, strict=True):
            assert_same_or_close(g, w, exact, rel)
    elif isinstance(want, float):
        assert got == pytest.approx(want, rel=rel)
    else:
        assert got == want
