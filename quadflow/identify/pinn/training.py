"""The PINN's training (one job: the trainable quantities, the stages and their optimisers).

:class:`Fitter` owns the networks (:class:`~.networks.WindowNets`) and the log-parameterised physical quantities
of one fit and runs the stages "fit" (Adam), "ramp", "adam", "lbfgs" and "refit" (L-BFGS, strong-Wolfe) on the
loss of :mod:`.residuals`. :func:`torch_threads` sets torch's CPU thread count for the duration of a fit and
restores the caller's setting (no process-wide side effect).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch

from ...errors import ConfigError
from ...flight import Flight
from ...params import GROUP_NAMES, PARAM_NAMES, groups_from_params
from ..base import Prior, model_for
from .config import PINNConfig
from .data import physical_from_theta
from .networks import WindowNets
from .residuals import Problem, build_problem, losses, states_on


@contextmanager
def torch_threads(n: int | None) -> Iterator[int]:
    """Within the block torch uses ``n`` CPU threads (None: leaves torch's setting alone); the caller's setting is
    restored on exit, also after an error. Yields the thread count in effect."""
    old = torch.get_num_threads()
    if n is None:
        yield old
        return
    torch.set_num_threads(n)
    try:
        yield n
    finally:
        torch.set_num_threads(old)


def resolve_device(name: str) -> torch.device:
    """``PINNConfig.device`` -> a torch device ("auto": CUDA when torch sees one, else CPU)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("PINNConfig.device='cuda' but torch sees no CUDA device; use 'auto' or 'cpu'")
    return torch.device(name)


class Diverged(Exception):
    """A loss became non-finite during training."""


class Fitter:
    """Networks, physical quantities and training stages of one PINN fit."""

    def __init__(self, flight: Flight, prior: Prior, cfg: PINNConfig, theta0: np.ndarray,
                 chans: tuple[str, ...], Y: np.ndarray, sig: np.ndarray, device: torch.device) -> None:
        self.flight, self.prior, self.cfg = flight, prior, cfg
        self.dev = device
        self.dt_ = torch.float64 if cfg.dtype == "float64" else torch.float32
        self.model = model_for(flight, small_angle=cfg.small_angle)
        self.gen = torch.Generator(device="cpu").manual_seed(int(cfg.seed))
        self.chans = chans
        self.k = 6 if cfg.residual == "second_order" else 12
        self.dt = flight.dt
        self.prob: Problem = build_problem(flight, cfg, chans, self.k, Y, sig, self.gen, device, self.dt_)
        self.nets = WindowNets(self.prob.nw, cfg.hidden, cfg.layers, self.k, self.gen, self.dt_,
                               cfg.first_scale).to(device)
        self.known_vec = None
        if cfg.parameterisation == "groups":
            lv0 = np.log(theta0)
            self.names = list(GROUP_NAMES)
        else:
            p0 = physical_from_theta(theta0, prior.known)
            self.free = [i for i, p in enumerate(PARAM_NAMES) if p not in prior.known]
            self.known_vec = torch.tensor(np.log(p0), dtype=self.dt_, device=device)
            lv0 = np.log(p0[self.free])
            self.names = [PARAM_NAMES[i] for i in self.free]
        self.bounds = self._log_bounds()
        self.logp = torch.nn.Parameter(torch.tensor(self._z_from_log(lv0), dtype=self.dt_, device=device))
        self.history: dict[str, list[list[float]]] = {}
        self.t_start = time.perf_counter()
        self.stopped_early = False

    def _log_bounds(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        b = self.prior.bounds
        lo = np.full(len(self.names), -np.inf)
        hi = np.full(len(self.names), np.inf)
        anyb = False
        for i, nme in enumerate(self.names):
            if nme in b:
                lo[i] = math.log(b[nme][0]) if b[nme][0] > 0 else -np.inf
                hi[i] = math.log(b[nme][1])
                anyb = True
        if not anyb:
            return None
        return (torch.tensor(lo, dtype=self.dt_, device=self.dev), torch.tensor(hi, dtype=self.dt_, device=self.dev))

    # -------------------------------------------------------------- model pieces
    def log_values(self) -> torch.Tensor:
        """Logs of the trained quantities; bounds enforced smoothly (sigmoid between two bounds, softplus
        below an upper bound) so that every optimiser, L-BFGS included, respects them."""
        z = self.logp
        if self.bounds is None:
            return z
        lo, hi = self.bounds
        both = torch.isfinite(lo) & torch.isfinite(hi)
        upper = ~torch.isfinite(lo) & torch.isfinite(hi)
        lo0 = torch.where(both, lo, torch.zeros_like(lo))
        hi0 = torch.where(both | upper, hi, torch.zeros_like(hi))
        return torch.where(both, lo0 + (hi0 - lo0) * torch.sigmoid(z),
                           torch.where(upper, hi0 - torch.nn.functional.softplus(hi0 - z), z))

    def _z_from_log(self, lv: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`log_values` for the initial guess (clipped inside the bounds)."""
        if self.bounds is None:
            return lv
        lo, hi = (b.cpu().numpy() for b in self.bounds)
        z = lv.copy()
        for i in range(len(z)):
            if np.isfinite(lo[i]) and np.isfinite(hi[i]):
                q = np.clip((lv[i] - lo[i]) / (hi[i] - lo[i]), 1e-6, 1 - 1e-6)
                z[i] = math.log(q / (1 - q))
            elif np.isfinite(hi[i]):
                gap = max(hi[i] - lv[i], 1e-6)
                z[i] = hi[i] - math.log(math.expm1(gap)) if gap < 30 else lv[i]
        return z

    def theta(self) -> torch.Tensor:
        lv = self.log_values()
        if self.cfg.parameterisation == "groups":
            return torch.exp(lv)
        assert self.known_vec is not None  # set with parameterisation='physical'
        lp = self.known_vec.clone()
        lp[self.free] = lv
        return groups_from_params(torch.exp(lp))

    def states_on(self, tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """SI states at ``tau`` (:func:`.residuals.states_on`)."""
        return states_on(self.nets, self.prob, tau, self.k, self.cfg.small_angle)

    def losses(self, gamma_eff: float, pseudo_w: float) -> dict[str, torch.Tensor]:
        """The loss terms at the current networks and groups (:func:`.residuals.losses`)."""
        th = self.theta()
        return losses(self.nets, self.prob, self.cfg, self.model, th, self.k, gamma_eff, pseudo_w)

    def _record(self, stage: str, it: int, ls: dict[str, torch.Tensor], gamma_eff: float) -> None:
        self.history.setdefault(stage, []).append(
            [it, float(ls["total"].detach()), float(ls["data"].detach()), float(ls["physics"].detach()),
             float(ls["continuity"].detach()), gamma_eff])

    def _over_time(self) -> bool:
        lim = self.cfg.time_limit_s
        if lim is not None and time.perf_counter() - self.t_start > lim:
            self.stopped_early = True
            return True
        return False

    def _adam(self, stage: str, iters: int, gam: Any, pseudo_w: float, train_theta: bool) -> None:
        if iters <= 0 or self.stopped_early:
            return
        groups = [{"params": list(self.nets.parameters()), "lr": self.cfg.lr}]
        if train_theta:
            groups.append({"params": [self.logp], "lr": self.cfg.lr_params})
        opt = torch.optim.Adam(groups)
        every = max(1, iters // 50)
        for it in range(iters):
            g = gam(it)
            opt.zero_grad(set_to_none=True)
            ls = self.losses(g, pseudo_w)
            if not torch.isfinite(ls["total"]):
                raise Diverged(f"loss became non-finite in stage {stage} at iteration {it}")
            ls["total"].backward()
            if not train_theta:
                self.logp.grad = None
            opt.step()
            if it % every == 0 or it == iters - 1:
                self._record(stage, it, ls, g)
            if it % 20 == 0 and self._over_time():
                break

    def _lbfgs(self, stage: str, iters: int, gamma: float, train_theta: bool,
               train_nets: bool = True) -> tuple[bool, str]:
        if iters <= 0 or self.stopped_early or self._over_time():
            return True, f"L-BFGS ({stage}) skipped"
        params = (list(self.nets.parameters()) if train_nets else []) + ([self.logp] if train_theta else [])
        saved = [q.detach().clone() for q in params]
        opt = torch.optim.LBFGS(params, lr=1.0, max_iter=iters, max_eval=int(iters * 1.25) + 10, history_size=50,
                                tolerance_grad=1e-12, tolerance_change=1e-15, line_search_fn="strong_wolfe")
        n_eval = [0]

        def closure() -> torch.Tensor:
            opt.zero_grad(set_to_none=True)
            ls = self.losses(gamma, 0.0)
            ls["total"].backward()
            if n_eval[0] % 10 == 0:
                self._record(stage, n_eval[0], ls, gamma)
            n_eval[0] += 1
            return ls["total"]

        before = float(self.losses(gamma, 0.0)["total"].detach())
        try:
            opt.step(closure)
        except RuntimeError as e:  # pragma: no cover - numerical breakdown
            self._restore(params, saved)
            return False, f"L-BFGS ({stage}) failed ({e}); previous state kept"
        after = float(self.losses(gamma, 0.0)["total"].detach())
        if not math.isfinite(after) or after > before * (1 + 1e-9):
            self._restore(params, saved)
            return False, (f"L-BFGS ({stage}) did not decrease the loss ({before:.4g} -> {after:.4g}); previous "
                           "state kept")
        st = opt.state[opt.param_groups[0]["params"][0]]  # L-BFGS keeps its state on its first parameter
        n_iter = int(st.get("n_iter", 0))
        return True, f"L-BFGS ({stage}) {n_iter} iterations, {n_eval[0]} evaluations"

    @staticmethod
    def _restore(params: Sequence[torch.Tensor], saved: Sequence[torch.Tensor]) -> None:
        with torch.no_grad():
            for q, s in zip(params, saved):
                q.copy_(s)

    def train(self) -> tuple[bool, str, dict[str, float]]:
        """Stages: "fit" (Adam: data, pseudo data, weak physics; groups frozen), "ramp" (gamma raised
        geometrically from gamma * ramp_start to gamma with the groups frozen: ``ramp_levels`` L-BFGS runs of
        ``ramp_iters`` iterations, or one Adam run of ``ramp_iters`` iterations), "adam" (Adam, groups trained),
        "lbfgs" (L-BFGS on everything at gamma), "refit" (L-BFGS at gamma x refit_factor^(j/refit_levels),
        j = 1..refit_levels; groups trained if refit_theta)."""
        cfg = self.cfg
        gamma = cfg.gamma
        stage_t: dict[str, float] = {}
        t0 = time.perf_counter()
        g1 = gamma * cfg.ramp_start
        self._adam("fit", cfg.pretrain_iters, lambda it: g1, 1.0, train_theta=False)
        stage_t["fit"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        msgs = []
        ok_all = True
        if gamma > 0:
            if cfg.ramp_optimizer == "adam":
                n = max(cfg.ramp_iters, 1)
                self._adam("ramp", cfg.ramp_iters, lambda it: gamma * cfg.ramp_start ** (1.0 - it / n), 0.0,
                           train_theta=False)
            else:
                for j in range(0, cfg.ramp_levels + 1):
                    gj = gamma * cfg.ramp_start ** (1.0 - j / cfg.ramp_levels)
                    if j > 0:
                        ok, msg = self._lbfgs("ramp", cfg.ramp_iters, gj, train_theta=False)
                        ok_all &= ok
                        if not ok:
                            msgs.append(msg)
                    if cfg.theta_iters > 0:
                        # block step: the groups alone on the current trajectory (an equation-error estimate
                        # that corrects a poor initial guess before the trajectory is bent to it)
                        ok, msg = self._lbfgs("ramp_theta", cfg.theta_iters, gj, train_theta=True, train_nets=False)
        stage_t["ramp"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        self._adam("adam", cfg.adam_iters, lambda it: gamma, 0.0, train_theta=gamma > 0)
        stage_t["adam"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        if gamma > 0:
            ok, msg = self._lbfgs("lbfgs", cfg.lbfgs_iters, gamma, train_theta=True)
            ok_all &= ok
            msgs.append(msg)
            if cfg.refit_iters > 0:
                # stiffening refit: the physics (and continuity) weight raised geometrically to refit_factor x,
                # L-BFGS on the networks (and the groups unless refit_theta=False): the trajectory moves towards
                # the model-consistent (output-error) reconstruction, which averages the noise over many samples
                # instead of partly following it within each window. Started from the converged fit at gamma,
                # the stiffer problem stays within what L-BFGS resolves in a few hundred iterations
                t1 = time.perf_counter()
                stage_t["lbfgs"] = t1 - t0
                for j in range(1, cfg.refit_levels + 1):
                    gj = gamma * cfg.refit_factor ** (j / cfg.refit_levels)
                    ok, msg = self._lbfgs("refit", cfg.refit_iters, gj, train_theta=cfg.refit_theta)
                    msgs.append(msg)
                    # a refit run that does not lower its loss keeps the previous state (see _lbfgs): not a failure
                stage_t["refit"] = time.perf_counter() - t1
                return ok_all, "; ".join(msgs), stage_t
        else:
            msgs.append("gamma = 0: the physical quantities receive no gradient and stay at their initial guess")
        stage_t["lbfgs"] = time.perf_counter() - t0
        return ok_all, "; ".join(msgs), stage_t

    # -------------------------------------------------------------- outputs
    @torch.no_grad()
    def grid_states(self) -> np.ndarray:
        """Reconstructed states (N, 12) on the data grid: each sample from the window that starts at or before it
        (the shared boundary point from the later window), the last sample from the last window."""
        p = self.prob
        S, _ = self.states_on_nograd(p.tau)
        n = self.flight.n
        out = np.empty((n, 12))
        Sn = S.detach().cpu().numpy()
        idx = p.idx.cpu().numpy()
        val = p.valid.cpu().numpy()
        for w in range(p.nw):
            sel = val[w].copy()
            out[idx[w][sel]] = Sn[w][sel]
        return out

    def states_on_nograd(self, tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        with torch.enable_grad():  # forward-mode derivatives are explicit; grad mode is irrelevant but harmless
            s, a = self.states_on(tau)
        return s.detach(), None if a is None else a.detach()

    @torch.no_grad()
    def holdout_score(self) -> float | None:
        p = self.prob
        if not bool(p.hold_mask.any()):
            return None
        S, _ = self.states_on_nograd(p.tau)
        e = (S[..., p.ch] - p.Y[p.idx]) / p.sig
        m = p.hold_mask.to(e.dtype)[..., None] * p.obs[p.idx]
        return float((e * e * m).sum() / m.sum().clamp_min(1.0))
