"""quadflow's EKF against filterpy's ExtendedKalmanFilter on the same augmented model: speed and estimates.

Problem: the paper mission flown by ``benchmarks/logpath.py`` (noise seed ``--seed``), written as a tlog, read back
with ``load_source``; ``quadflow.identify.ekf.build_problem`` + ``adapt_noise`` prepare it with m and d known
(state: 12 states + the logs of Jx, Jy, Jz, b, k; Q, R, x0, P0 and the command-resolution covariance as
quadflow's fit uses them). Every filter runs one forward pass over the same record with the same noise model:

- ``quadflow numba``: ``ekf.run_filter(pb, "numba")`` (the compiled kernel: RK4 transition and its exact
  Jacobian, Joseph update);
- ``quadflow numpy``: ``ekf.run_filter(pb, "numpy")`` (the pure-numpy fallback);
- ``filterpy (quadflow's transition)``: ``ekf.run_filterpy_reference(pb)``: filterpy's update with quadflow's
  numpy transition and Jacobian plugged in (what the EKF benchmark compared before);
- ``filterpy (its own transition)``: filterpy used in its own idiom: a subclass whose ``predict_x`` integrates the
  augmented model (``QuadModel.rk4_step``, the one dynamics definition, on plain arrays), ``F`` set before each
  predict from an ``FJacobian`` written here the way filterpy's examples do (``F = I + A dt`` from the
  continuous-time Jacobian ``QuadModel.jacobians`` and the chain rule for the log-parameters), then
  ``update(z, HJacobian, Hx, residual=...)``. (filterpy's ``predict_update`` propagates ``x = F x + B u``, a linear
  transition, so a nonlinear model goes through ``predict`` + ``update``.)

Measured: steps per second (wall and CPU, best of ``--repeat``), the final parameter estimates of each pass against
the truth, and their differences. Writes ``benchmarks/results/peer_filterpy.json`` and ``.md``.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import logpath as lp  # noqa: E402
from benchutil import machine, write_result  # noqa: E402

from quadflow.identify import ekf  # noqa: E402


def filterpy_native(pb: Any) -> tuple[np.ndarray, float]:
    """filterpy's ExtendedKalmanFilter in its own idiom on problem ``pb``: returns (X (N, n), seconds)."""
    from filterpy.kalman import ExtendedKalmanFilter

    N, m = pb.Y.shape
    n = pb.x0.size
    model, spec, dt = pb.model, pb.spec, float(pb.dt)
    Lu = np.asarray(spec.Lu)
    Su = pb.Su if pb.Su is not None else np.zeros((N, 4, 4))
    I = np.eye(n)

    def FJacobian(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        th = spec.theta(x[12:])
        A, G = model.jacobians(x[:12], u, th)
        Aa = np.zeros((n, n))
        Aa[:12, :12] = A
        Aa[:12, 12:] = G @ (th[:, None] * Lu)
        return I + Aa * dt

    class QuadEKF(ExtendedKalmanFilter):
        def predict_x(self, u: Any = 0) -> None:
            x = self.x[:, 0]
            s = model.rk4_step(x[:12], u, spec.theta(x[12:]), dt)
            self.x = np.concatenate([s, x[12:]])[:, None]

    f = QuadEKF(dim_x=n, dim_z=m)
    f.x, f.P, f.R = pb.x0[:, None].copy(), pb.P0.copy(), np.diag(pb.Rd)
    H = np.zeros((m, n))
    H[np.arange(m), pb.obs] = 1.0
    wrap = pb.wrap
    Q0 = np.diag(pb.Qd)

    def residual(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        r = a - b
        r[wrap] = (r[wrap] + np.pi) % (2 * np.pi) - np.pi
        return r

    X = np.zeros((N, n))
    X[0] = pb.x0
    t0 = time.perf_counter()
    for k in range(1, N):
        u = pb.U[k - 1]
        x = f.x[:, 0]
        f.F = FJacobian(x, u)
        Q = Q0.copy()
        if np.any(Su[k - 1] != 0):
            B = ekf.input_matrix(model, x[:12], spec.theta(x[12:])) * (2.0 * u * dt)
            Q[:12, :12] += B @ Su[k - 1] @ B.T
        f.Q = Q
        f.predict(u=u)
        f.update(pb.Y[k][:, None], HJacobian=lambda _x: H, Hx=lambda _x: H @ _x, residual=residual)
        X[k] = f.x[:, 0]
    return X, time.perf_counter() - t0


def run(seed: int, repeat: int, folder: Path) -> dict[str, Any]:
    from quadflow.pipeline import load_source

    case = lp.make_case(seed, "tlog", folder, vehicle="paper", velocities="noisy")
    fl = load_source(case.path)[0]
    known = {"m": case.truth.m, "d": case.truth.d}
    pb, _ = ekf.adapt_noise(ekf.build_problem(fl, known=known))
    ekf.warm_up()
    n_steps = pb.Y.shape[0] - 1
    truth = np.log([getattr(case.truth, p) for p in pb.spec.names])
    runs: dict[str, list[tuple[float, float]]] = {}
    finals: dict[str, np.ndarray] = {}

    def timed(name: str, fn: Any) -> None:
        c0, w0 = time.process_time(), time.perf_counter()
        X = fn()
        runs.setdefault(name, []).append((time.perf_counter() - w0, time.process_time() - c0))
        finals[name] = X[-1]

    for _ in range(repeat):
        if ekf.HAVE_NUMBA:
            timed("quadflow_numba", lambda: ekf.run_filter(pb, "numba", store=False).X)
        timed("quadflow_numpy", lambda: ekf.run_filter(pb, "numpy", store=False).X)
        timed("filterpy_quadflow_transition", lambda: ekf.run_filterpy_reference(pb)[0])
        timed("filterpy_native", lambda: filterpy_native(pb)[0])
    out: dict[str, Any] = {"seed": seed, "n_steps": n_steps, "state_dim": int(pb.x0.size),
                           "channels": len(pb.channels), "estimated": list(pb.spec.names), "filters": {}}
    for name, v in runs.items():
        w, c = min(a for a, _ in v), min(b for _, b in v)
        xf = finals[name]
        rel = np.exp(xf[12:] - truth) - 1.0
        out["filters"][name] = {"steps_per_s": n_steps / w, "steps_per_cpu_s": n_steps / c, "best_wall_s": w,
                                "final_rel_error": dict(zip(pb.spec.names, rel.tolist()))}
    base = "filterpy_native"
    for name, f in out["filters"].items():
        f["speed_vs_filterpy_native"] = f["steps_per_cpu_s"] / out["filters"][base]["steps_per_cpu_s"]
        f["max_abs_diff_final_logparams_vs_numba"] = (
            float(np.max(np.abs(finals[name][12:] - finals["quadflow_numba"][12:]))) if "quadflow_numba" in finals
            else None)
    case.path.unlink(missing_ok=True)
    return out


def markdown(o: dict[str, Any]) -> str:
    r = o["result"]
    L = ["# quadflow EKF vs filterpy ExtendedKalmanFilter (same augmented model, one forward pass)", "",
         f"{o['date']}, {o['machine']['note']}. filterpy {o.get('filterpy_version')}. {r['n_steps']} steps, "
         f"{r['state_dim']} states, {r['channels']} channels; m and d known.", "",
         "| filter | steps/s (CPU) | steps/s (wall) | × filterpy (own transition) | "
         + " | ".join(f"final error {p}" for p in r["estimated"]) + " | max abs. difference of the final "
         "log-parameters vs numba |", "|---|---|---|---|" + "---|" * len(r["estimated"]) + "---|"]
    for name, f in r["filters"].items():
        L.append(f"| {name} | {f['steps_per_cpu_s']:.0f} | {f['steps_per_s']:.0f} | "
                 f"{f['speed_vs_filterpy_native']:.2f} | "
                 + " | ".join(f"{100 * f['final_rel_error'][p]:+.3f} %" for p in r["estimated"])
                 + f" | {f['max_abs_diff_final_logparams_vs_numba']:.1e} |")
    L += ["", "Final error: the filter's last estimate of each parameter against the truth (one pass; quadflow's "
          "fit adds a smoother and its checks on top). filterpy's own transition differs from quadflow's in the "
          "Jacobian's discretisation (F = I + A dt against the RK4 step's exact Jacobian), hence its small "
          "differences in the estimates.", ""]
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", type=Path, default=HERE / "results" / "peer_filterpy.json")
    a = ap.parse_args(argv)
    import filterpy

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench-fp-") as tmp:
        res = run(a.seed, a.repeat, Path(tmp))
    o = {"benchmark": "bench_peer_filterpy", "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
         "machine": machine(), "filterpy_version": filterpy.__version__, "numba": ekf.HAVE_NUMBA, "result": res,
         "elapsed_s": time.perf_counter() - t0}
    write_result(a.out, o, markdown(o))
    print(markdown(o))
    return 0


if __name__ == "__main__":
    sys.exit(main())
