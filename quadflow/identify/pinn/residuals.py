"""The PINN's loss (one job: the tensors of one fit and the data, physics and continuity terms, eqs. 17-19).

:func:`build_problem` cuts the record into windows and prepares the scaled tensors (:class:`Problem`);
:func:`losses` evaluates the terms for given networks and groups. The physics residual goes through the one
dynamics definition, :mod:`quadflow.model`'s torch path: ``QuadModel.rk4_step`` (integrated residual, the command
held over each sample interval) or ``QuadModel.f`` (pointwise and second-order residuals at collocation points).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ...flight import Flight
from ...model import STATE_NAMES, QuadModel
from .config import PINNConfig
from .data import OUT6, fill_missing, pseudo_states
from .networks import WindowNets


@dataclass
class Problem:
    """Tensors of one fit (windows, scaling, data, masks)."""

    nw: int
    L: int  # sample intervals per window
    idx: torch.Tensor  # (nw, L+1) sample index (clipped)
    valid: torch.Tensor  # (nw, L+1) bool: a real sample
    tau: torch.Tensor  # (nw, L+1, 1)
    h: float  # time scale [s] (tau = (t - c_w)/h)
    centre: torch.Tensor  # (nw,)
    offset: torch.Tensor  # (nw, 1, k) output offset per window (network units -> SI)
    sc: torch.Tensor  # (k,) output scale
    sc12: torch.Tensor  # (12,) state scale
    Y: torch.Tensor  # (N, nout) observations (missing samples 0, see obs)
    obs: torch.Tensor  # (N, nout) 1.0 where the sample is observed, 0.0 where missing
    sig: torch.Tensor  # (nout,)
    ch: list[int]  # state indices of the observed channels
    data_mask: torch.Tensor  # (nw, L+1) included in the data term
    hold_mask: torch.Tensor  # (nw, L+1) held out
    pseudo: torch.Tensor  # (N, 12)
    pseudo_ch: list[int]  # unmeasured state indices with pseudo data
    U: torch.Tensor  # (N, 4)
    phys_mask: torch.Tensor  # (nw, L) interval k -> k+1 inside the record
    tau_col: torch.Tensor | None  # (nw, nc, 1) collocation points
    u_col: torch.Tensor | None  # (nw, nc, 4)
    col_mask: torch.Tensor | None  # (nw, nc)
    dt: float  # sample interval [s]


def build_problem(flight: Flight, cfg: PINNConfig, chans: Sequence[str], k: int, Y_np: np.ndarray,
                  sig_np: np.ndarray, gen: torch.Generator, dev: torch.device, dty: torch.dtype) -> Problem:
    """Windows, scales, offsets, data, masks and collocation points of one fit. ``k`` network outputs (12, or 6
    for the second-order residual); ``Y_np`` (N, nout) the data (NaN = missing), ``sig_np`` their noise; random
    draws (hold-out, collocation points) from ``gen``."""
    fl = flight
    n, dt = fl.n, fl.dt
    if cfg.window is None:
        L = n - 1
    else:
        L = max(2, int(round(cfg.window / dt)))
        L = min(L, n - 1)
    nw = int(math.ceil((n - 1) / L))
    raw = np.arange(nw)[:, None] * L + np.arange(L + 1)[None, :]
    valid = raw <= n - 1
    idx = np.minimum(raw, n - 1)
    t_raw = fl.t[0] + raw * dt  # extrapolated time for padded points
    centre = fl.t[0] + (np.arange(nw) * L + 0.5 * L) * dt
    h = 0.5 * L * dt if cfg.scale else 1.0
    tau = (t_raw - centre[:, None]) / h if cfg.scale else t_raw - 0.0 * centre[:, None]
    if not cfg.scale:
        centre = np.zeros(nw)
    ch = [STATE_NAMES.index(c) for c in chans]
    obs = np.isfinite(Y_np)
    Y_np = fill_missing(Y_np)
    pseudo = pseudo_states(fl, chans, Y_np, cfg.small_angle)
    # scales of the 12 states: spread of the (pseudo) trajectory, floored by the noise and a small absolute
    if cfg.output_scale == "window" and nw > 1:
        sc12 = np.median(np.stack([pseudo[idx[w][valid[w]]].std(axis=0) for w in range(nw)]), axis=0)
    else:
        sc12 = np.std(pseudo, axis=0)
    floor = np.array([0.05] * 3 + [0.05] * 3 + [0.01] * 3 + [0.02] * 3)
    for i, c in enumerate(ch):
        floor[c] = max(floor[c], 3.0 * sig_np[i])
    sc12 = np.maximum(sc12, floor)
    out_idx = list(range(12)) if k == 12 else list(OUT6)
    if cfg.scale:
        off = np.stack([pseudo[idx[w][valid[w]]].mean(axis=0) for w in range(nw)])[:, None, out_idx]
        sc = sc12[out_idx]
    else:
        off = np.zeros((nw, 1, k))
        sc = np.ones(k)
        sc12 = np.ones(12)
    # data masks (hold-out drawn with the local generator)
    data_mask = valid.copy()
    hold = np.zeros_like(valid)
    if cfg.holdout > 0:
        r = torch.rand(n, generator=gen, dtype=torch.float64).numpy()
        held = r < cfg.holdout
        hold = valid & held[idx]
        data_mask = valid & ~held[idx]
    phys_mask = raw[:, 1:] <= n - 1
    U = fl.U
    tau_col = u_col = col_mask = None
    if cfg.residual != "integrated":
        nc_total = cfg.n_collocation or (n - 1)
        nc = max(1, int(math.ceil(nc_total / nw)))
        tc = torch.rand(nw, nc, generator=gen, dtype=torch.float64).numpy()  # in [0, 1)
        t_col = fl.t[0] + (np.arange(nw)[:, None] * L + tc * L) * dt
        col_mask = t_col <= fl.t[-1]
        k_col = np.clip(np.floor((t_col - fl.t[0]) / dt + 1e-9).astype(int), 0, n - 2)
        u_col = U[k_col]
        tcol = (t_col - centre[:, None]) / h if cfg.scale else t_col
        tau_col = torch.tensor(tcol[..., None], dtype=dty, device=dev)
        u_col = torch.tensor(u_col, dtype=dty, device=dev)
        col_mask = torch.tensor(col_mask, device=dev)
    unmeasured = [i for i in range(12) if i not in ch]
    T = lambda a: torch.tensor(a, dtype=dty, device=dev)  # noqa: E731
    return Problem(
        nw=nw, L=L, idx=torch.tensor(idx, device=dev), valid=torch.tensor(valid, device=dev),
        tau=T(tau[..., None]), h=h, centre=T(centre), offset=T(off), sc=T(sc), sc12=T(sc12), Y=T(Y_np),
        obs=T(obs.astype(float)), sig=T(sig_np), ch=ch, data_mask=torch.tensor(data_mask, device=dev),
        hold_mask=torch.tensor(hold, device=dev), pseudo=T(pseudo), pseudo_ch=unmeasured, U=T(U),
        phys_mask=torch.tensor(phys_mask, device=dev), tau_col=tau_col, u_col=u_col, col_mask=col_mask, dt=dt)


def to_si(p: Problem, outs: list[torch.Tensor]) -> list[torch.Tensor]:
    """Network units -> SI: value ``offset + scale * n``, j-th time derivative ``scale * n^(j) / h^j``."""
    res = [p.offset + p.sc * outs[0]]
    for j, d in enumerate(outs[1:], start=1):
        res.append(p.sc * d / (p.h ** j))
    return res


def states_on(nets: WindowNets, p: Problem, tau: torch.Tensor, k: int, small_angle: bool
              ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """SI states (nw, n, 12) at ``tau``; for the 6-output network also returns d(states)/dt of p-dot and w
    (nw, n, 6) for the second-order residual."""
    if k == 12:
        return to_si(p, nets(tau))[0], None
    y, dy, d2y = to_si(p, nets(tau, order=2))
    pos, ang = y[..., 0:3], y[..., 3:6]
    vel, dang = dy[..., 0:3], dy[..., 3:6]
    acc, d2ang = d2y[..., 0:3], d2y[..., 3:6]
    if small_angle:
        w, dw = dang, d2ang
    else:
        ph, th = ang[..., 0], ang[..., 1]
        dph, dth, dps = dang[..., 0], dang[..., 1], dang[..., 2]
        d2ph, d2th, d2ps = d2ang[..., 0], d2ang[..., 1], d2ang[..., 2]
        sf, cf, st, ct = torch.sin(ph), torch.cos(ph), torch.sin(th), torch.cos(th)
        w = torch.stack([dph - st * dps, cf * dth + sf * ct * dps, -sf * dth + cf * ct * dps], dim=-1)
        dw = torch.stack([
            d2ph - ct * dth * dps - st * d2ps,
            -sf * dph * dth + cf * d2th + (cf * ct * dph - sf * st * dth) * dps + sf * ct * d2ps,
            -cf * dph * dth - sf * d2th + (-sf * ct * dph - cf * st * dth) * dps + cf * ct * d2ps,
        ], dim=-1)
    s = torch.cat([pos, vel, ang, w], dim=-1)
    return s, torch.cat([acc, dw], dim=-1)


def losses(nets: WindowNets, p: Problem, cfg: PINNConfig, model: QuadModel, th: torch.Tensor, k: int,
           gamma_eff: float, pseudo_w: float) -> dict[str, torch.Tensor]:
    """The loss terms (eq. 17-19) of networks ``nets`` with groups ``th``: "data" (sigma-normalised), "pseudo"
    (pseudo data of the unmeasured states, weight ``pseudo_w``), "physics", "continuity" and "total" (with
    ``gamma_eff`` times ``physics_weight`` on the physics and continuity terms)."""
    dt = p.dt
    S, _ = states_on(nets, p, p.tau, k, cfg.small_angle)  # (nw, L+1, 12)
    # data term (eq. 18), sigma-normalised
    Yw = p.Y[p.idx]  # (nw, L+1, nout)
    e = (S[..., p.ch] - Yw) / p.sig
    m = p.data_mask.to(e.dtype)[..., None] * p.obs[p.idx]
    data = (e * e * m).sum() / m.sum()
    out = {"data": data}
    if pseudo_w > 0 and p.pseudo_ch:
        ep = (S[..., p.pseudo_ch] - p.pseudo[p.idx][..., p.pseudo_ch]) / p.sc12[p.pseudo_ch]
        mv = p.valid.to(e.dtype)[..., None]
        out["pseudo"] = (ep * ep * mv).sum() / (mv.sum() * ep.shape[-1])
    # physics term (eq. 19)
    if cfg.residual == "integrated":
        u = p.U[p.idx[:, :-1]]
        pred = model.rk4_step(S[:, :-1], u, th, dt, cfg.rk4_substeps)
        r = (S[:, 1:] - pred) / (p.sc12 * dt / p.h)
        mp = p.phys_mask.to(r.dtype)[..., None]
    else:
        assert p.tau_col is not None and p.u_col is not None and p.col_mask is not None  # built for these
        Sc, acc = states_on(nets, p, p.tau_col, k, cfg.small_angle)
        f = model.f(0.0, Sc, p.u_col, th)
        if cfg.residual == "pointwise":
            dS = to_si(p, nets(p.tau_col, order=1))[1]
            r = (dS - f) * p.h / p.sc12
        else:
            fr = torch.cat([f[..., 3:6], f[..., 9:12]], dim=-1)
            scr = torch.cat([p.sc12[0:3], p.sc12[6:9]]) / (p.h * p.h)
            assert acc is not None  # the 6-output network returns accelerations
            r = (acc - fr) / scr
        mp = p.col_mask.to(r.dtype)[..., None]
    phys = (r * r * mp).sum() / (mp.sum() * r.shape[-1])
    out["physics"] = phys
    if p.nw > 1 and cfg.continuity > 0:
        c = (S[:-1, -1] - S[1:, 0]) / (p.sc12 * dt / p.h)
        out["continuity"] = (c * c).mean()
    else:
        out["continuity"] = torch.zeros((), dtype=p.Y.dtype, device=p.Y.device)
    total = data + pseudo_w * out.get("pseudo", 0.0) + gamma_eff * cfg.physics_weight * (
        phys + cfg.continuity * out["continuity"])
    out["total"] = total
    return out
