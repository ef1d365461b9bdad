"""Reports: parameter tables and performance-index tables as text, Markdown and JSON (formatting only).

Nothing here identifies anything: the functions take :class:`~quadflow.identify.base.IdentificationResult`
objects and index tables (:func:`quadflow.metrics.performance_indices`) and lay them out.

Structure: each table is first built as a :class:`Table` (title, column headers, rows of *strings*, notes);
renderers turn a Table into text (:func:`render_text`) or Markdown (:func:`render_markdown`). An HTML report is
one more renderer over the same Tables. Quantities the data and anchors do not determine (``value`` None:
unidentifiable, not determined) are always shown as ``—`` with their status, never as a number; in JSON they
are ``null``.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from ._atomic import atomic_write_text
from ._validate import json_safe
from .errors import ConfigError
from .identify.base import Estimate, EstimateStatus, IdentificationResult
from .metrics import INDEX_NAMES
from .params import GROUP_NAMES, PARAM_NAMES

__all__ = [
    "DASH", "Table", "format_index_tables", "format_parameter_table", "index_tables", "parameter_table",
    "parameter_table_view", "render_markdown", "render_text", "to_json", "write_json",
]

DASH = "—"
"""What an undetermined quantity shows instead of a number."""

_VAR_UNITS = {"x": "m", "y": "m", "z": "m", "vx": "m/s", "vy": "m/s", "vz": "m/s", "phi": "rad", "theta": "rad",
              "psi": "rad", "w1": "rad/s", "w2": "rad/s", "w3": "rad/s"}
_VAR_LABEL = {"x": "x position", "y": "y position", "z": "z position", "phi": "ϕ roll angle",
              "theta": "θ pitch angle", "psi": "ψ yaw angle"}


@dataclass(frozen=True)
class Table:
    """A formatted table: every cell already a string. Renderers only lay it out."""

    title: str
    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    notes: tuple[str, ...] = ()


# ====================================================================== parameter table


def _labels(results: Sequence[IdentificationResult], labels: Sequence[str] | None) -> list[str]:
    if labels is not None:
        if len(labels) != len(results):
            raise ConfigError(f"labels has {len(labels)} entries for {len(results)} results")
        if len(set(labels)) != len(labels):
            raise ConfigError(f"labels must be unique, got {list(labels)}")
        return [str(x) for x in labels]
    out: list[str] = []
    seen: dict[str, int] = {}
    for r in results:
        seen[r.method] = seen.get(r.method, 0) + 1
        out.append(r.method if seen[r.method] == 1 else f"{r.method}#{seen[r.method]}")
    return out


def _check_results(results: Any) -> list[IdentificationResult]:
    if isinstance(results, IdentificationResult):
        results = [results]
    results = list(results)
    if not results:
        raise ConfigError("need at least one IdentificationResult")
    for r in results:
        if not isinstance(r, IdentificationResult):
            raise ConfigError(f"expected IdentificationResult objects, got {type(r).__name__}")
    return results


def _quantity_order(results: Sequence[IdentificationResult]) -> list[tuple[str, str]]:
    """(kind, name) rows: groups, physical parameters, derived figures (union, stable order)."""
    rows = [("group", g) for g in GROUP_NAMES] + [("param", p) for p in PARAM_NAMES]
    der: list[str] = []
    for r in results:
        for k in r.derived:
            if k not in der:
                der.append(k)
    return rows + [("derived", d) for d in der]


def _get(r: IdentificationResult, kind: str, name: str) -> Estimate | None:
    src = {"group": r.groups, "param": r.params, "derived": r.derived}[kind]
    return src.get(name)


def parameter_table(results: IdentificationResult | Sequence[IdentificationResult], *,
                    labels: Sequence[str] | None = None) -> pd.DataFrame:
    """One row per quantity (the five groups, the seven physical parameters, the derived figures).

    Columns (MultiIndex ``(label, field)``): for every result ``value, std, ci95_low, ci95_high, status`` and,
    when the truth of that quantity is known, ``error_%``; plus ``("", "kind")``, ``("", "unit")`` and
    ``("truth", "value")`` when any truth is known. Undetermined quantities hold :data:`DASH` in every numeric
    column of that method -- never a number. ``attrs["methods"]`` lists the labels.
    """
    results = _check_results(results)
    labs = _labels(results, labels)
    order = _quantity_order(results)
    has_truth = any(e is not None and e.truth is not None for r in results for k, n in order
                    for e in [_get(r, k, n)])
    data: dict[tuple[str, str], list[Any]] = {("", "kind"): [], ("", "unit"): []}
    if has_truth:
        data[("truth", "value")] = []
    for lab in labs:
        for f in ("value", "std", "ci95_low", "ci95_high", "status"):
            data[(lab, f)] = []
        if has_truth:
            data[(lab, "error_%")] = []
    for kind, name in order:
        ests = [_get(r, kind, name) for r in results]
        unit = next((e.unit for e in ests if e is not None), "")
        truth = next((e.truth for e in ests if e is not None and e.truth is not None), None)
        data[("", "kind")].append(kind)
        data[("", "unit")].append(unit)
        if has_truth:
            data[("truth", "value")].append(truth if truth is not None else DASH)
        for lab, e in zip(labs, ests):
            if e is None or e.value is None:
                for f in ("value", "std", "ci95_low", "ci95_high"):
                    data[(lab, f)].append(DASH)
                data[(lab, "status")].append("absent" if e is None else e.status)
                if has_truth:
                    data[(lab, "error_%")].append(DASH)
                continue
            ci = e.ci95
            data[(lab, "value")].append(float(e.value))
            data[(lab, "std")].append(DASH if e.std is None else float(e.std))
            data[(lab, "ci95_low")].append(DASH if ci is None else float(ci[0]))
            data[(lab, "ci95_high")].append(DASH if ci is None else float(ci[1]))
            data[(lab, "status")].append(e.status)
            if has_truth:
                re_ = e.rel_error
                data[(lab, "error_%")].append(DASH if re_ is None or e.status == EstimateStatus.KNOWN else 100.0 * re_)
    df = pd.DataFrame(data, index=pd.Index([n for _, n in order], name="quantity"))
    df.columns = pd.MultiIndex.from_tuples(list(data))  # data's keys, in the columns' order
    df.attrs["methods"] = labs
    df.attrs["truth_known"] = has_truth
    return df


def _fmt_num(v: Any, digits: int = 5) -> str:
    if isinstance(v, str):
        return v
    if v is None:
        return DASH
    v = float(v)
    if not math.isfinite(v):
        return DASH
    if v == 0:
        return "0"
    a = abs(v)
    if 1e-3 <= a < 1e5:
        return f"{v:.{digits}g}"
    return f"{v:.{max(digits - 2, 2)}e}"


def parameter_table_view(results: IdentificationResult | Sequence[IdentificationResult], *,
                         labels: Sequence[str] | None = None, digits: int = 5) -> Table:
    """The parameter table as a :class:`Table` of strings (value ± std, 95 % CI, status, truth, error %)."""
    df = parameter_table(results, labels=labels)
    labs = df.attrs["methods"]
    has_truth = df.attrs["truth_known"]
    header = ["quantity", "unit"] + (["truth"] if has_truth else [])
    for lab in labs:
        header += [f"{lab} value", f"{lab} ±std", f"{lab} 95% CI", f"{lab} status"]
        if has_truth:
            header.append(f"{lab} error %")
    rows = []
    for name in df.index:
        row = [str(name), str(df.loc[name, ("", "unit")])]
        if has_truth:
            row.append(_fmt_num(df.loc[name, ("truth", "value")], digits))
        for lab in labs:
            v = df.loc[name, (lab, "value")]
            lo, hi = df.loc[name, (lab, "ci95_low")], df.loc[name, (lab, "ci95_high")]
            row.append(_fmt_num(v, digits))
            row.append(_fmt_num(df.loc[name, (lab, "std")], 3))
            row.append(DASH if isinstance(lo, str) or isinstance(hi, str)
                       else f"[{_fmt_num(lo, digits)}, {_fmt_num(hi, digits)}]")
            row.append(str(df.loc[name, (lab, "status")]))
            if has_truth:
                er = df.loc[name, (lab, "error_%")]
                row.append(er if isinstance(er, str) else f"{er:+.3f}")
        rows.append(tuple(row))
    results_l = _check_results(results)
    notes = []
    for lab, r in zip(labs, results_l):
        known = ", ".join(f"{k}={v:g}" for k, v in r.known.items()) or "none"
        notes.append(f"{lab}: status {r.status} ({r.message}); known anchors: {known}")
        notes.extend(f"{lab}: warning: {w}" for w in r.warnings)
    notes.append(f"{DASH} = not determined by the data and the anchors (see status); never reported as a number")
    return Table(title="Identified parameters", header=tuple(header), rows=tuple(rows), notes=tuple(notes))


# ====================================================================== index tables


def index_tables(indices: Mapping[str, pd.DataFrame], *, variables: Sequence[str] | None = None
                 ) -> dict[str, pd.DataFrame]:
    """Per-variable tables like the paper's Tables 2-7: rows = methods, columns MAE MSE ISE IAE ITAE.

    ``indices`` maps a method label to its :func:`quadflow.metrics.performance_indices` table; all must use
    the same convention. Each returned table has ``attrs["title"]`` naming the variable, its unit and the
    convention, and ``attrs["convention"]``.
    """
    if not isinstance(indices, Mapping) or not indices:
        raise ConfigError("indices must be a non-empty mapping method -> performance_indices table")
    convs = {str(df.attrs.get("convention")) for df in indices.values()}
    if len(convs) != 1:
        raise ConfigError(f"index tables mix conventions {sorted(convs)}; compute them all with one convention")
    conv = convs.pop()
    for m, df in indices.items():
        if not isinstance(df, pd.DataFrame) or list(df.columns) != list(INDEX_NAMES):
            raise ConfigError(f"indices[{m!r}] is not a performance_indices table (columns {list(INDEX_NAMES)})")
    if variables is None:
        variables = []
        for df in indices.values():
            variables += [v for v in df.index if v not in variables]
    out = {}
    for var in variables:
        rows = {m: df.loc[var] for m, df in indices.items() if var in df.index}
        if not rows:
            raise ConfigError(f"no index table holds variable {var!r}")
        t = pd.DataFrame(rows).T[list(INDEX_NAMES)]
        t.index.name = "method"
        unit = _VAR_UNITS.get(var, "")
        what = "sums over samples (paper convention)" if conv == "paper" else "integrals over time (× dt)"
        t.attrs.update({"variable": var, "unit": unit, "convention": conv,
                        "title": f"Performance indices for the {_VAR_LABEL.get(var, var)} model errors "
                                 f"expressed in {unit or 'units'} — ISE/IAE/ITAE as {what}"})
        out[var] = t
    return out


def _index_view(t: pd.DataFrame) -> Table:
    rows = tuple((str(m),) + tuple(_fmt_num(t.loc[m, c], 4) for c in INDEX_NAMES) for m in t.index)
    return Table(title=t.attrs.get("title", ""), header=("method",) + tuple(INDEX_NAMES), rows=rows)


# ====================================================================== renderers


def render_text(table: Table) -> str:
    """Plain text with aligned columns (terminal)."""
    cols = list(zip(*([table.header] + list(table.rows)))) if table.rows else [[h] for h in table.header]
    widths = [max(len(str(c)) for c in col) for col in cols]

    def line(cells: Sequence[str]) -> str:
        return "  ".join(str(c).rjust(w) if i else str(c).ljust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    out = [table.title, "=" * len(table.title), line(table.header), line(["-" * w for w in widths])]
    out += [line(r) for r in table.rows]
    out += [f"  {n}" for n in table.notes]
    return "\n".join(out) + "\n"


def _md_cell(s: str) -> str:
    return str(s).replace("|", "\\|").replace("\n", " ")


def render_markdown(table: Table) -> str:
    """GitHub-flavoured Markdown table with the title as a bold caption and notes as a list."""
    out = [f"**{_md_cell(table.title)}**", "", "| " + " | ".join(_md_cell(h) for h in table.header) + " |",
           "|" + "|".join(["---"] + ["---:"] * (len(table.header) - 1)) + "|"]
    out += ["| " + " | ".join(_md_cell(c) for c in r) + " |" for r in table.rows]
    if table.notes:
        out.append("")
        out += [f"- {_md_cell(n)}" for n in table.notes]
    return "\n".join(out) + "\n"


_RENDERERS = {"text": render_text, "markdown": render_markdown}


def _renderer(style: str) -> Any:
    try:
        return _RENDERERS[style]
    except KeyError:
        raise ConfigError(f"style must be one of {sorted(_RENDERERS)}, got {style!r}") from None


def format_parameter_table(results: IdentificationResult | Sequence[IdentificationResult], *,
                           labels: Sequence[str] | None = None, style: str = "text", digits: int = 5) -> str:
    """The parameter table as plain text (``style="text"``, default) or Markdown (``style="markdown"``)."""
    return _renderer(style)(parameter_table_view(results, labels=labels, digits=digits))


def format_index_tables(indices: Mapping[str, pd.DataFrame], *, variables: Sequence[str] | None = None,
                        style: str = "text") -> str:
    """All per-variable index tables (:func:`index_tables`) as text or Markdown, one after the other."""
    r = _renderer(style)
    return "\n".join(r(_index_view(t)) for t in index_tables(indices, variables=variables).values())


# ====================================================================== JSON


def _jsonable(v: Any) -> Any:
    """JSON-able form of report values: the shared sanitiser (:func:`quadflow._validate.json_safe`)."""
    return json_safe(v)


def _param_records(results: list[IdentificationResult], labs: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for lab, r in zip(labs, results):
        recs = {}
        for name, e in r.estimates().items():
            d = e.to_dict()
            if e.value is None:  # never a number for an undetermined quantity
                d.update(value=None, std=None, ci95=None, rel_error=None)
            recs[name] = d
        out[lab] = recs
    return out


def to_json(*, results: IdentificationResult | Sequence[IdentificationResult] | None = None,
            indices: Mapping[str, pd.DataFrame] | None = None, free_run: Mapping[str, Any] | None = None,
            labels: Sequence[str] | None = None, meta: Mapping[str, Any] | None = None, indent: int = 2) -> str:
    """A JSON document: parameter estimates per method (null for undetermined quantities), each result's summary
    (``IdentificationResult.to_dict``), the per-variable index tables with their convention, free-run results
    (``FreeRunResult.to_dict()`` or mapping) and free-form ``meta``. Strict JSON (no NaN: non-finite -> null)."""
    doc: dict[str, Any] = {"format": "quadflow.report", "version": 1, "meta": dict(meta or {})}
    if results is not None:
        res = _check_results(results)
        labs = _labels(res, labels)
        doc["parameters"] = _param_records(res, labs)
        summaries = {}
        for lab, r in zip(labs, res):
            d = r.to_dict()
            for grp in ("groups", "params", "derived"):
                for e in d.get(grp, {}).values():
                    if e.get("value") is None:
                        e.update(value=None, std=None, ci95=None, rel_error=None)
            summaries[lab] = d
        doc["results"] = summaries
    if indices is not None:
        tabs = index_tables(indices)
        doc["index_tables"] = {
            var: {"title": t.attrs["title"], "convention": t.attrs["convention"], "unit": t.attrs["unit"],
                  "rows": {m: {c: t.loc[m, c] for c in INDEX_NAMES} for m in t.index}}
            for var, t in tabs.items()}
    if free_run is not None:
        doc["free_run"] = {k: (v.to_dict() if hasattr(v, "to_dict") else v) for k, v in free_run.items()}
    return json.dumps(_jsonable(doc), indent=indent, allow_nan=False, ensure_ascii=False)


def write_json(path: str | os.PathLike[str], **kwargs: Any) -> Path:
    """Write :func:`to_json` (same keyword arguments) to ``path`` atomically
    (:func:`quadflow._atomic.atomic_write_text`)."""
    return atomic_write_text(path, to_json(**kwargs))
