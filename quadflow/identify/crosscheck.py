"""The cross-method check: converged methods that disagree on a quantity lose the label identified."""

from __future__ import annotations

import math
from collections.abc import Mapping

from ..params import GROUP_NAMES, PARAM_NAMES
from .drift import apply_drift
from .identifiability import depends_on
from .result import IdentificationResult
from .status import DISAGREE_N_SIGMA, RELIABLE_STATUSES, EstimateStatus, FitStatus

__all__ = ["cross_check"]


def cross_check(results: Mapping[str, IdentificationResult], *, n_sigma: float = DISAGREE_N_SIGMA
                ) -> tuple[dict[str, IdentificationResult], list[str]]:
    """Compare the methods that converged, group by group (and derived figure by derived figure).

    Where two converged methods' estimates of a quantity differ by more than ``n_sigma`` combined standard
    deviations, every such method's estimate is relabelled :attr:`EstimateStatus.DISAGREE` (none of them is
    called identified) and a note says by how much. Physical parameters derived from a disputed group are
    relabelled too. First, when least squares' drift check fired (b/m on the two halves of the flight differ,
    :mod:`.drift`), b/m and what scales with it lose the label identified in every converged method. Returns the
    new results and the notes.
    """
    out = dict(results)
    notes: list[str] = []
    lsq = results.get("lsq")
    drift = lsq.diagnostics.get("drift") if lsq is not None else None
    b_ok = lsq is not None and lsq.groups.get("b_over_m") is not None and lsq.groups["b_over_m"].value is not None
    if isinstance(drift, Mapping) and drift.get("fires") and b_ok:
        out, note = apply_drift(out, drift)
        notes.append(note)
    results = out
    ok = {m: r for m, r in results.items() if r.status == FitStatus.CONVERGED}
    names = list(GROUP_NAMES) + ["hover_thrust"]
    for name in names:
        vals = {}
        for m, r in ok.items():
            e = r.estimates().get(name)
            if e is not None and e.value is not None and e.std is not None and e.status in RELIABLE_STATUSES:
                vals[m] = (e.value, e.std)
        worst = None
        ms = list(vals)
        for i in range(len(ms)):
            for j in range(i + 1, len(ms)):
                (va, sa), (vb, sb) = vals[ms[i]], vals[ms[j]]
                comb = math.hypot(sa, sb)
                k = abs(va - vb) / comb if comb > 0 else (math.inf if va != vb else 0.0)
                if k > n_sigma and (worst is None or k > worst[0]):
                    worst = (k, ms[i], ms[j], va, vb)
        if worst is None:
            continue
        k, ma, mb, va, vb = worst
        note = (f"methods disagree on {name}: {ma} {va:.5g} vs {mb} {vb:.5g} "
                f"({(vb - va) / abs(va):+.1%}, {k:.1f} combined sigma > {n_sigma:g})")
        notes.append(note)
        for m in vals:
            r = out[m].relabel(name, EstimateStatus.DISAGREE, note)
            if name in GROUP_NAMES:
                for p in PARAM_NAMES:
                    pe = r.params.get(p)
                    if (pe is not None and pe.status in RELIABLE_STATUSES and pe.status != EstimateStatus.KNOWN
                            and name in depends_on(p, r.known)):
                        r = r.relabel(p, EstimateStatus.DISAGREE, f"derived from {name}, on which the methods disagree")
            out[m] = r
    return out, notes
