"""The PINN's networks (one job: batched per-window tanh networks of normalised time and their exact time
derivatives).

:class:`WindowNets` holds ``nw`` independent MLPs ``R -> R^k`` with weights stacked ``(nw, fan_in, fan_out)``: one
``torch.baddbmm`` per layer evaluates every window at once. Derivatives with respect to the input (first and
second order) are propagated in forward mode alongside the values, exactly.
"""

from __future__ import annotations

import math

import torch


class WindowNets(torch.nn.Module):
    """``nw`` independent tanh MLPs R -> R^k, batched: weights (nw, fan_in, fan_out), one baddbmm per layer."""

    def __init__(self, nw: int, hidden: int, layers: int, k: int, gen: torch.Generator,
                 dtype: torch.dtype, first_scale: float = 1.0) -> None:
        super().__init__()
        dims = [1] + [hidden] * layers + [k]
        self.W = torch.nn.ParameterList()
        self.b = torch.nn.ParameterList()
        for i, (a, c) in enumerate(zip(dims[:-1], dims[1:])):
            std = math.sqrt(2.0 / (a + c))
            b = torch.zeros(nw, 1, c, dtype=torch.float64)
            if i == 0:
                # one input in [-1, 1]: weights O(first_scale) and biases spread over the same range put the tanh
                # transitions across the window (Xavier's ~0.25 leaves every feature nearly linear in tau)
                std = first_scale
                b = (2.0 * torch.rand(nw, 1, c, generator=gen, dtype=torch.float64) - 1.0) * first_scale
            if i == len(dims) - 2:
                std *= 0.1  # small output layer: the trajectory starts near the window offsets
            w = torch.randn(nw, a, c, generator=gen, dtype=torch.float64) * std
            self.W.append(torch.nn.Parameter(w.to(dtype)))
            self.b.append(torch.nn.Parameter(b.to(dtype)))

    def forward(self, tau: torch.Tensor, order: int = 0) -> list[torch.Tensor]:
        """Outputs at ``tau`` (nw, n, 1) and their first ``order`` time derivatives (exact forward mode), each
        (nw, n, k), in network units (derivatives w.r.t. tau)."""
        h = tau
        dh = torch.ones_like(tau) if order >= 1 else None
        d2h = torch.zeros_like(tau) if order >= 2 else None
        nl = len(self.W)
        for i in range(nl):
            W, b = self.W[i], self.b[i]
            z = torch.baddbmm(b, h, W)
            dz = torch.bmm(dh, W) if dh is not None else None
            d2z = torch.bmm(d2h, W) if d2h is not None else None
            if i == nl - 1:
                h, dh, d2h = z, dz, d2z
                break
            a = torch.tanh(z)
            g = 1.0 - a * a
            if d2z is not None and dz is not None:
                d2h = g * d2z - 2.0 * a * g * dz * dz
            if dz is not None:
                dh = g * dz
            h = a
        out = [h]
        if order >= 1 and dh is not None:
            out.append(dh)
        if order >= 2 and d2h is not None:
            out.append(d2h)
        return out

