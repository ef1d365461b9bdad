"""EKF identifier: accuracy over noise seeds and speed against filterpy.

Scenarios (all closed-loop co-simulation with ``quadflow.sources.cosim.fly``, measured x y z phi theta psi with
sigma 0.05 m / 0.01 rad, commands known, m and d known as in the paper):

- ``paper``: Table 1 truth, the paper-like 15 s mission at 100 Hz, ``--seeds`` noise draws (default 10, seeds
  0..9). RMS over seeds of the relative error per parameter, the mean normalised error (error/sigma), mean
  NIS and how often the chi-square test passes, filtered-state MAE per output channel. Targets: Jx, Jy <= 0.5 %,
  Jz <= 1 %, b <= 0.05 %, k <= 1.5 %; state MAE <= 0.008 m and <= 0.0015 rad.
- ``euler``: the same flights with the paper's first-order discretisation (default process noise and a small
  one), to show its bias.
- ``random``: ``--vehicles`` random plausible quadrotors (mass 0.3-2 kg, arm 0.1-0.3 m, thrust-to-weight 1.8-3,
  '+' and PX4 'X' layouts alternating), ``--vehicle-seeds`` noise draws each; targets twice the paper's.
- ``bad_initial``: deliberately bad initial guesses; the verdict must be not_converged or the truth (4 sigma).
- ``speed``: on one paper flight, our compiled loop (numba), our numpy loop and filterpy's
  ExtendedKalmanFilter driven with the same transition and Jacobian (``EKFProblem.transition``), interleaved,
  best of ``--repeat``; steps per second and the max difference of the estimates.

The machine is shared (2 cores, several engineers): speeds are best-of-N and the JSON says the machine was
loaded. Writes ``benchmarks/results/ekf.json`` and ``ekf.md`` (atomic).

Usage: ``python benchmarks/bench_ekf.py [--seeds 10] [--vehicles 6] [--vehicle-seeds 10] [--repeat 3]``
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from quadflow._atomic import atomic_write_text  # noqa: E402
from quadflow.identify import ekf  # noqa: E402
from quadflow.identify.ekf import EKFConfig  # noqa: E402
from quadflow.params import PLUS_PAPER, PX4_QUAD_X, TABLE1, QuadParams  # noqa: E402
from quadflow.sources.cosim import DEFAULT_NOISE, fly  # noqa: E402

UNKNOWN = ("Jx", "Jy", "Jz", "b", "k")
TARGET_REL = {"Jx": 0.005, "Jy": 0.005, "Jz": 0.01, "b": 0.0005, "k": 0.015}
TARGET_MAE = {"pos": 0.008, "ang": 0.0015}
POS, ANG = ("x", "y", "z"), ("phi", "theta", "psi")


def _summary(results: list, flights: list) -> dict:
    err = np.array([[r.params[p].rel_error if r.params[p].value is not None else np.nan for p in UNKNOWN]
                    for r in results])
    zsc = np.array([[(r.params[p].value - r.params[p].truth) / r.params[p].std
                     if r.params[p].value is not None and r.params[p].std else np.nan for p in UNKNOWN]
                    for r in results])
    mae = {c: [] for c in POS + ANG}
    for r, f in zip(results, flights):
        for c in POS + ANG:
            j = ("x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi").index(c)
            n = len(r.states)
            mae[c].append(float(np.mean(np.abs(r.states[c].to_numpy() - f.S[:n, j]))))
    return {
        "n": len(results),
        "rms_rel_error": {p: float(np.sqrt(np.nanmean(err[:, i] ** 2))) for i, p in enumerate(UNKNOWN)},
        "mean_rel_error": {p: float(np.nanmean(err[:, i])) for i, p in enumerate(UNKNOWN)},
        "rms_error_over_sigma": {p: float(np.sqrt(np.nanmean(zsc[:, i] ** 2))) for i, p in enumerate(UNKNOWN)},
        "mean_reported_rel_std": {p: float(np.nanmean([r.params[p].std / r.params[p].value for r in results
                                                       if r.params[p].value])) for p in UNKNOWN},
        "state_mae": {c: float(np.mean(v)) for c, v in mae.items()},
        "state_mae_pos_mean": float(np.mean([np.mean(mae[c]) for c in POS])),
        "state_mae_ang_mean": float(np.mean([np.mean(mae[c]) for c in ANG])),
        "nis_mean": float(np.mean([r.diagnostics.get("nis_mean", np.nan) for r in results])),
        "nis_consistent_fraction": float(np.mean([bool(r.diagnostics.get("nis_consistent")) for r in results])),
        "converged_fraction": float(np.mean([r.status == "converged" for r in results])),
        "statuses": [r.status for r in results],
        "fit_s_mean": float(np.mean([r.elapsed_s for r in results])),
    }


def _check(summary: dict, factor: float) -> dict:
    ok = {p: summary["rms_rel_error"][p] <= factor * TARGET_REL[p] for p in UNKNOWN}
    ok["state_mae_pos"] = max(summary["state_mae"][c] for c in POS) <= factor * TARGET_MAE["pos"]
    ok["state_mae_ang"] = max(summary["state_mae"][c] for c in ANG) <= factor * TARGET_MAE["ang"]
    return {"factor": factor, "pass": ok, "all_pass": all(ok.values())}


def random_vehicle(rng: np.random.Generator) -> QuadParams:
    """A plausible quadrotor: m 0.3-2 kg, d 0.1-0.3 m, thrust-to-weight 1.8-3, J from m d^2, k from b."""
    m = rng.uniform(0.3, 2.0)
    d = rng.uniform(0.1, 0.3)
    tw = rng.uniform(1.8, 3.0)
    b = tw * m * 9.81 / 4.0
    jx = m * d**2 * rng.uniform(1.0, 2.0)
    jy = jx * rng.uniform(0.8, 1.25)
    jz = (jx + jy) * rng.uniform(0.65, 0.95)
    k = b * rng.uniform(0.01, 0.03)
    return QuadParams(m=m, d=d, Jx=jx, Jy=jy, Jz=jz, b=b, k=k)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--vehicles", type=int, default=6)
    ap.add_argument("--vehicle-seeds", type=int, default=10)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "ekf.json")
    a = ap.parse_args(argv)
    t_all = time.perf_counter()
    ekf.warm_up()
    out: dict = {
        "benchmark": "bench_ekf", "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
                    "note": "shared 2-core machine, loaded by other engineers' jobs: speeds are best-of-N"},
        "numba": ekf.HAVE_NUMBA, "config": EKFConfig().to_dict(), "noise": dict(DEFAULT_NOISE),
        "targets": {"rel": TARGET_REL, "state_mae": TARGET_MAE},
    }
    try:
        import numba
        out["numba_version"] = numba.__version__
    except ImportError:
        pass

    # ------------------------------------------------------------ paper scenario
    flights = [fly("paper", params=TABLE1, noise=DEFAULT_NOISE, seed=s) for s in range(a.seeds)]
    res = [ekf.fit(f) for f in flights]
    paper = _summary(res, flights)
    paper["check"] = _check(paper, 1.0)
    paper["per_seed"] = [{"seed": s, "status": r.status,
                          "rel_error": {p: r.params[p].rel_error for p in UNKNOWN},
                          "rel_std": {p: r.params[p].std / r.params[p].value for p in UNKNOWN},
                          "nis_mean": r.diagnostics["nis_mean"], "message": r.message}
                         for s, r in enumerate(res)]
    out["paper"] = paper
    print("paper RMS rel error %:", {p: round(100 * v, 3) for p, v in paper["rms_rel_error"].items()},
          "MAE", round(paper["state_mae_pos_mean"], 5), round(paper["state_mae_ang_mean"], 5),
          "NIS", round(paper["nis_mean"], 3), "pass", paper["check"]["all_pass"], flush=True)

    sm = [ekf.fit(f, config=EKFConfig(smoother=True)) for f in flights[: min(3, a.seeds)]]
    out["paper_smoother"] = {k: v for k, v in _summary(sm, flights[: len(sm)]).items()
                             if k in ("n", "state_mae", "state_mae_pos_mean", "state_mae_ang_mean", "rms_rel_error")}

    # ------------------------------------------------------------ euler
    eu = {}
    for lab, cfg in (("default_q", EKFConfig(discretization="euler")),
                     ("small_q", EKFConfig(discretization="euler", q_vel=1e-4, q_rate=1e-4)),
                     ("rk4_small_q", EKFConfig(q_vel=1e-4, q_rate=1e-4))):
        r = [ekf.fit(f, config=cfg) for f in flights]
        s = _summary(r, flights)
        eu[lab] = {k: s[k] for k in ("rms_rel_error", "mean_rel_error", "rms_error_over_sigma", "nis_mean",
                                      "converged_fraction")}
    out["euler"] = eu
    print("euler mean rel error %:", {k: {p: round(100 * v, 3) for p, v in d["mean_rel_error"].items()}
                                      for k, d in eu.items()}, flush=True)

    # ------------------------------------------------------------ random vehicles
    rng = np.random.default_rng(2026)
    veh = []
    for i in range(a.vehicles):
        p = random_vehicle(rng)
        lay = PLUS_PAPER if i % 2 == 0 else PX4_QUAD_X
        fl, rr = [], []
        try:
            for s in range(a.vehicle_seeds):
                f = fly("paper", params=p, layout=lay, noise=DEFAULT_NOISE, seed=100 + s)
                fl.append(f)
                rr.append(ekf.fit(f))
        except Exception as e:  # a vehicle the controller cannot fly is recorded, not hidden
            veh.append({"params": p.as_dict(), "layout": lay.name, "error": f"{type(e).__name__}: {e}"})
            continue
        s = _summary(rr, fl)
        s["check"] = _check(s, 2.0)
        s = {"params": p.as_dict(), "layout": lay.name, **s}
        veh.append(s)
        print(f"vehicle {i} {lay.name} m={p.m:.2f} d={p.d:.3f} T/W={4 * p.b / (p.m * 9.81):.2f}",
              {q: round(100 * v, 3) for q, v in s["rms_rel_error"].items()}, "pass", s["check"]["all_pass"],
              flush=True)
    out["random_vehicles"] = veh

    # ------------------------------------------------------------ bad initial guesses
    f0 = flights[0]
    t = TABLE1
    bad = []
    for lab, init, cfg in (
        ("x3 / x0.3 mixed", {"Jx": 3 * t.Jx, "Jy": 0.3 * t.Jy, "Jz": 2 * t.Jz, "b": 1.5 * t.b, "k": 0.4 * t.k},
         EKFConfig()),
        ("all x2, over-confident 5 %", {"Jx": 2 * t.Jx, "Jy": 2 * t.Jy, "Jz": 2 * t.Jz, "b": 0.8 * t.b,
                                        "k": 2 * t.k}, EKFConfig(initial_rel_std=0.05)),
        ("all x5", {p: 5 * getattr(t, p) for p in UNKNOWN}, EKFConfig()),
        ("all x0.2", {p: 0.2 * getattr(t, p) for p in UNKNOWN}, EKFConfig()),
    ):
        r = ekf.fit(f0, initial=init, config=cfg)
        within = all(r.params[p].value is not None and r.params[p].std
                     and abs(r.params[p].value - r.params[p].truth) < 4 * r.params[p].std for p in UNKNOWN)
        bad.append({"case": lab, "status": r.status, "message": r.message, "within_4_sigma": bool(within),
                    "ok": bool(r.status != "converged" or within),
                    "rel_error": {p: r.params[p].rel_error for p in UNKNOWN}})
        print("bad initial", lab, r.status, "within 4 sigma" if within else "", flush=True)
    out["bad_initial"] = bad

    # ------------------------------------------------------------ speed vs filterpy
    pb = ekf.build_problem(f0)
    speed: dict = {"n_steps": pb.Y.shape[0] - 1, "state_dim": int(pb.x0.size), "channels": len(pb.channels)}
    try:
        import filterpy
        speed["filterpy_version"] = filterpy.__version__
        have_fp = True
    except ImportError:
        have_fp = False
        speed["filterpy"] = "not installed"
    times = {"numba": [], "numpy": [], "filterpy": []}
    X_ref = None
    outs = {}
    for _ in range(a.repeat):
        if ekf.HAVE_NUMBA:
            o = ekf.run_filter(pb, "numba")
            times["numba"].append(o.filter_s)
            outs["numba"] = o
        o = ekf.run_filter(pb, "numpy")
        times["numpy"].append(o.filter_s)
        outs["numpy"] = o
        if have_fp:
            X_ref, P_ref, ts = ekf.run_filterpy_reference(pb)
            times["filterpy"].append(ts)
    nstep = speed["n_steps"]
    for k, v in times.items():
        if v:
            speed[f"{k}_steps_per_s"] = nstep / min(v)
    if have_fp:
        for k, o in outs.items():
            speed[f"max_abs_diff_{k}_vs_filterpy"] = {
                "final_log_params": float(np.max(np.abs(o.X[-1, 12:] - X_ref[-1, 12:]))),
                "state_trajectory": float(np.max(np.abs(o.X - X_ref))),
                "final_P_rel": float(np.max(np.abs(o.Plast - P_ref)) / np.max(np.abs(P_ref))),
            }
            speed[f"speedup_{k}_vs_filterpy"] = speed[f"{k}_steps_per_s"] / speed["filterpy_steps_per_s"]
    out["speed"] = speed
    print("speed", {k: (round(v, 1) if isinstance(v, float) else v) for k, v in speed.items()}, flush=True)
    out["total_s"] = time.perf_counter() - t_all

    atomic_write_text(a.out, json.dumps(out, indent=1, default=float))
    atomic_write_text(a.out.with_suffix(".md"), _markdown(out))
    print(f"wrote {a.out} and {a.out.with_suffix('.md')} in {out['total_s']:.0f} s")
    return 0


def _pct(v: float) -> str:
    return f"{100 * v:.3f} %"


def _markdown(o: dict) -> str:
    p = o["paper"]
    L = ["# EKF benchmark (benchmarks/bench_ekf.py)", "",
         f"{o['date']}; {o['machine']['note']}; numba: {o.get('numba_version', 'not installed')}.", "",
         f"## Paper scenario: Table 1, 15 s mission at 100 Hz, {p['n']} noise seeds, m and d known", "",
         "| parameter | RMS rel. error | target | mean rel. error | mean reported rel. std | RMS error/sigma |",
         "|---|---|---|---|---|---|"]
    for q in UNKNOWN:
        L.append(f"| {q} | {_pct(p['rms_rel_error'][q])} | {_pct(TARGET_REL[q])} | {_pct(p['mean_rel_error'][q])} | "
                 f"{_pct(p['mean_reported_rel_std'][q])} | {p['rms_error_over_sigma'][q]:.2f} |")
    L += ["", "Filtered-state MAE (mean over seeds): " + ", ".join(f"{c} {v:.5f}" for c, v in p["state_mae"].items())
          + f" (targets {TARGET_MAE['pos']} m, {TARGET_MAE['ang']} rad).",
          f"Mean NIS {p['nis_mean']:.3f} (6 channels), chi-square test passed in {p['nis_consistent_fraction']:.0%}, "
          f"converged in {p['converged_fraction']:.0%}. All targets met: {p['check']['all_pass']} "
          f"({p['check']['pass']}).", ""]
    if "paper_smoother" in o:
        s = o["paper_smoother"]
        L += [f"RTS smoother ({s['n']} seeds): state MAE pos {s['state_mae_pos_mean']:.5f} m, "
              f"ang {s['state_mae_ang_mean']:.5f} rad.", ""]
    L += ["## First-order (Euler) discretisation vs RK4 (same flights): mean relative error", "",
          "| variant | " + " | ".join(UNKNOWN) + " | RMS err/sigma (max) | NIS |",
          "|---|" + "---|" * (len(UNKNOWN) + 2)]
    for k, d in o["euler"].items():
        L.append(f"| {k} | " + " | ".join(_pct(d["mean_rel_error"][q]) for q in UNKNOWN)
                 + f" | {max(d['rms_error_over_sigma'].values()):.2f} | {d['nis_mean']:.3f} |")
    L += ["", "## Random plausible quadrotors (targets x2)", "",
          "| layout | m | d | T/W | " + " | ".join(UNKNOWN) + " | MAE pos | MAE ang | pass |",
          "|---|---|---|---|" + "---|" * (len(UNKNOWN) + 3)]
    for v in o["random_vehicles"]:
        pr = v["params"]
        tw = 4 * pr["b"] / (pr["m"] * 9.81)
        if "error" in v:
            L.append(f"| {v['layout']} | {pr['m']:.2f} | {pr['d']:.3f} | {tw:.2f} | {v['error']} |")
            continue
        L.append(f"| {v['layout']} | {pr['m']:.2f} | {pr['d']:.3f} | {tw:.2f} | "
                 + " | ".join(_pct(v["rms_rel_error"][q]) for q in UNKNOWN)
                 + f" | {max(v['state_mae'][c] for c in POS):.4f} | {max(v['state_mae'][c] for c in ANG):.5f} | "
                 f"{v['check']['all_pass']} |")
    L += ["", "## Bad initial guesses (paper flight, seed 0)", "", "| case | status | within 4 sigma | ok |",
          "|---|---|---|---|"]
    for b in o["bad_initial"]:
        L.append(f"| {b['case']} | {b['status']} | {b['within_4_sigma']} | {b['ok']} |")
    s = o["speed"]
    L += ["", f"## Speed ({s['n_steps']} steps, {s['state_dim']} states, {s['channels']} channels; best of N, "
          "loaded machine)", ""]
    for k in ("numba", "numpy", "filterpy"):
        if f"{k}_steps_per_s" in s:
            L.append(f"- {k}: {s[f'{k}_steps_per_s']:.0f} steps/s"
                     + (f" ({s[f'speedup_{k}_vs_filterpy']:.1f}x filterpy; max |diff| final log-params "
                        f"{s[f'max_abs_diff_{k}_vs_filterpy']['final_log_params']:.1e}, states "
                        f"{s[f'max_abs_diff_{k}_vs_filterpy']['state_trajectory']:.1e})"
                        if f"speedup_{k}_vs_filterpy" in s else ""))
    L.append("")
    return "\n".join(L)


if __name__ == "__main__":
    raise SystemExit(main())
