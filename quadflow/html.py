"""HTML reports: one more renderer over :mod:`quadflow.report`'s Tables, a self-contained page per mission and
the batch summary page (formatting only: nothing here identifies anything or reads logs).

- :func:`render_html` lays out a :class:`quadflow.report.Table` as an HTML ``<table>`` (title above, notes as a
  list), like :func:`quadflow.report.render_text` and :func:`quadflow.report.render_markdown`.
- :func:`mission_html` is a whole page for one :class:`quadflow.pipeline.MissionReport`: metadata, the
  parameter table, each method's status and warnings, the index tables (their titles name the convention), the
  free-run tables, noise, the autopilot's hover references, notes, and the figures embedded as ``data:`` URIs, so
  the page stays readable when moved or mailed on its own.
- :func:`page` wraps a body into a page with quadflow's style sheet and a small script that, once the page has
  loaded, marks every image that failed to load (class ``broken`` and a visible note) and records the counts on
  ``<body data-images-ok=... data-images-broken=...>`` — readable by a person and by a headless browser.

Every piece of text is escaped (:func:`html.escape`); link targets are relative URLs, percent-encoded
(:func:`href`), so log names with spaces, ``#``, ``?`` or non-ASCII letters link correctly.
"""

from __future__ import annotations

import base64
import collections
import dataclasses
import html as _html
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Any
from urllib.parse import quote

from .report import DASH, Table, index_tables, parameter_table_view

if TYPE_CHECKING:  # pragma: no cover
    from .pipeline import MissionReport

__all__ = ["CSS", "esc", "href", "mission_html", "page", "render_html", "summary_page"]

CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; margin: 1.5em; color: #222; }
h1 { font-size: 1.4em; } h2 { font-size: 1.15em; margin-top: 1.6em; }
table { border-collapse: collapse; margin: 0.6em 0 1.2em 0; font-size: 0.85em; }
p.caption { font-weight: bold; margin: 0.8em 0 0.2em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.2em 0.45em; white-space: nowrap; }
th { background: #f0f0f0; position: sticky; top: 0; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
tr.failed td { background: #fde8e8; } tr.resumed td:first-child { color: #666; }
.wide { overflow-x: auto; max-width: 100%; }
.status-identified, .status-known { color: #126b12; } .status-weak { color: #8a6d00; }
.status-unreliable, .status-methods-disagree, .status-failed, .status-not-converged,
.status-physically-impossible { color: #b00020; }
ul.notes { font-size: 0.85em; color: #444; } .warn { color: #8a4b00; } .err { color: #b00020; }
figure { display: inline-block; margin: 0.5em 1em 0.5em 0; } figure img { max-width: 640px; width: 100%; }
figcaption { font-size: 0.8em; color: #555; }
img.broken { outline: 2px dashed #b00020; min-width: 120px; min-height: 40px; }
.broken-note { color: #b00020; font-weight: bold; }
dl.meta { display: grid; grid-template-columns: max-content auto; gap: 0.15em 1em; font-size: 0.9em; }
dl.meta dt { color: #555; } dl.meta dd { margin: 0; }
.status-consistent { color: #126b12; } .status-disagree { color: #b00020; font-weight: bold; }
.status-too-few { color: #666; } tr.disagree td { background: #fff1e0; }
td.pairs { white-space: normal; min-width: 16em; max-width: 30em; }
"""

_IMAGE_CHECK = """
window.addEventListener("load", function () {
  var ok = 0, bad = 0;
  for (var i = 0; i < document.images.length; i++) {
    var im = document.images[i];
    if (im.complete && im.naturalWidth > 0) { im.setAttribute("data-loaded", "1"); ok++; continue; }
    im.setAttribute("data-loaded", "0"); im.classList.add("broken"); bad++;
    var note = document.createElement("span"); note.className = "broken-note";
    note.textContent = " figure missing: " + im.getAttribute("src"); im.parentNode.insertBefore(note, im.nextSibling);
  }
  document.body.setAttribute("data-images-ok", String(ok));
  document.body.setAttribute("data-images-broken", String(bad));
});
"""


def esc(text: Any) -> str:
    """``text`` as HTML-escaped text (quotes included)."""
    return _html.escape(str(text), quote=True)


def href(rel: str | PurePosixPath) -> str:
    """A relative link target (POSIX path relative to the page) as a percent-encoded URL, escaped for an
    attribute; a trailing ``/`` (a folder) is kept. Absolute paths, backslashes and ``..`` anywhere but at the
    start are refused (ValueError): report links stay inside the report's folder tree."""
    text = str(rel)
    parts = text.split("/")
    lead = 0
    while lead < len(parts) and parts[lead] == "..":
        lead += 1
    if text.startswith("/") or "\\" in text or ".." in parts[lead:] or PurePosixPath(text).is_absolute():
        raise ValueError(f"report links must be relative paths inside the report, got {rel!r}")
    return esc(quote(text, safe="/"))


def _status_class(s: str) -> str:
    return "status-" + "".join(c if c.isalnum() else "-" for c in str(s).strip().lower())


def _is_number_cell(s: str) -> bool:
    t = s.replace("±", "").replace("%", "").replace("+", "").replace(",", "").strip()
    if not t or t == DASH:
        return False
    try:
        float(t.split()[0])
    except ValueError:
        return False
    return True


def render_html(table: Table, *, links: Mapping[tuple[int, int], str] | None = None,
                row_classes: Sequence[str] | None = None, status_columns: Iterable[int] = (),
                column_classes: Mapping[int, str] | None = None) -> str:
    """``table`` as an HTML ``<table>`` (title as a ``<p class="caption">`` above it, notes as a list after it).

    Parameters
    ----------
    links
        ``(row, column) -> relative link`` (see :func:`href`): that cell becomes a link.
    row_classes
        One CSS class per row ("" for none), e.g. "failed".
    status_columns
        Columns holding a status word: their cells get a ``status-<word>`` class (coloured by :data:`CSS`).
    column_classes
        ``column -> CSS class`` added to every cell of that column (e.g. "pairs": long text that wraps).
    """
    links = dict(links or {})
    status_cols = set(status_columns)
    col_classes = dict(column_classes or {})
    out = []
    if table.title:
        out.append(f'<p class="caption">{esc(table.title)}</p>')
    out.append('<div class="wide"><table>')
    out.append("<thead><tr>" + "".join(f"<th>{esc(h)}</th>" for h in table.header) + "</tr></thead><tbody>")
    for i, row in enumerate(table.rows):
        cls = row_classes[i] if row_classes is not None and i < len(row_classes) else ""
        out.append(f'<tr class="{esc(cls)}">' if cls else "<tr>")
        for j, cell in enumerate(row):
            text = esc(cell)
            if (i, j) in links:
                text = f'<a href="{href(links[(i, j)])}">{text}</a>'
            classes = [col_classes[j]] if j in col_classes else []
            if j in status_cols:
                classes.append(_status_class(cell))
            elif _is_number_cell(str(cell)):
                classes.append("num")
            out.append(f'<td class="{" ".join(classes)}">{text}</td>' if classes else f"<td>{text}</td>")
        out.append("</tr>")
    out.append("</tbody></table></div>")
    if table.notes:
        out.append('<ul class="notes">' + "".join(f"<li>{esc(n)}</li>" for n in table.notes) + "</ul>")
    return "\n".join(out) + "\n"


def page(title: str, body: str, *, generator: str = "quadflow") -> str:
    """A whole HTML5 page: ``title``, quadflow's style sheet, ``body`` (already HTML) and the image check."""
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<meta name=\"generator\" content=\"{esc(generator)}\">\n"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n"
            f"<title>{esc(title)}</title>\n<style>{CSS}</style>\n<script>{_IMAGE_CHECK}</script>\n</head>\n"
            f"<body>\n{body}\n</body>\n</html>\n")


def _meta_list(items: Sequence[tuple[str, Any]]) -> str:
    return ('<dl class="meta">' + "".join(f"<dt>{esc(k)}</dt><dd>{esc(v)}</dd>" for k, v in items if v not in
                                         (None, "")) + "</dl>")


def _index_table(t: Any) -> Table:
    from .metrics import INDEX_NAMES
    from .report import _fmt_num

    rows = tuple((str(m),) + tuple(_fmt_num(t.loc[m, c], 4) for c in INDEX_NAMES) for m in t.index)
    return Table(title=t.attrs.get("title", ""), header=("method",) + tuple(INDEX_NAMES), rows=rows)


def _figure_tags(folder: Path) -> list[str]:
    tags = []
    for png in sorted(folder.glob("*.png"), key=lambda p: (not p.name.startswith("fig"), p.name)):
        data = base64.b64encode(png.read_bytes()).decode("ascii")
        tags.append(f'<figure><img alt="{esc(png.stem)}" src="data:image/png;base64,{data}">'
                    f"<figcaption>{esc(png.name)}</figcaption></figure>")
    return tags


def mission_html(report: MissionReport, *, figures_dir: str | Path | None = None,
                 links: Sequence[tuple[str, str]] = ()) -> str:
    """A self-contained HTML page for one mission (see the module text).

    Parameters
    ----------
    report
        The mission (:func:`quadflow.pipeline.identify_flight`).
    figures_dir
        A folder of PNG figures to embed (a report folder's ``figures/``); None or missing: no figures.
    links
        ``(text, relative link)`` pairs listed at the top (e.g. the report folder, the summary page).
    """
    from .metrics import CONVENTIONS
    from .pipeline import noise_lines, reference_comparison

    f = report.flight
    m = f.meta
    body = [f"<h1>Mission: {esc(report.name)}</h1>"]
    if links:
        body.append("<p>" + " · ".join(f'<a href="{href(u)}">{esc(t)}</a>' for t, u in links) + "</p>")
    body.append(_meta_list([
        ("source", m.source_file or "(in memory)"), ("kind", m.source_kind), ("vehicle", m.vehicle),
        ("duration", f"{f.duration:.2f} s"), ("sample rate", f"{m.sample_rate:g} Hz"),
        ("rotor layout", m.layout.name), ("segment (log clock)", f"{m.segment[0]:.2f} – {m.segment[1]:.2f} s"),
        ("index convention", CONVENTIONS[report.convention]),
        ("free-run", "in-sample" if report.holdout == 0 else f"held-out last {report.holdout:.0%}"),
        ("time taken", f"{report.elapsed_s:.2f} s")]))
    if report.results:
        view = parameter_table_view(list(report.results.values()), labels=list(report.results))
        # the statuses and warnings are listed below, once, with their colours
        view = dataclasses.replace(view, notes=tuple(n for n in view.notes if n.startswith(DASH)))
        status_cols = [j for j, h in enumerate(view.header) if h.endswith(" status")]
        body.append(render_html(view, status_columns=status_cols))
        items = []
        for method, r in report.results.items():
            items.append(f'<li><b>{esc(method)}</b>: <span class="{_status_class(r.status)}">{esc(r.status)}</span>'
                         f" in {r.elapsed_s:.2f} s: {esc(r.message)}"
                         + "".join(f'<br><span class="warn">warning: {esc(w)}</span>' for w in r.warnings)
                         + "</li>")
        body.append("<ul>" + "".join(items) + "</ul>")
    if report.failures:
        body.append("<h2>Failures</h2><ul>" + "".join(f'<li class="err"><b>{esc(k)}</b>: {esc(v)}</li>'
                                                     for k, v in report.failures.items()) + "</ul>")
    if report.indices:
        body.append(f"<h2>Reconstructed states vs reference over the fitted part "
                    f"({esc(CONVENTIONS[report.convention])})</h2>")
        body.extend(render_html(_index_table(t)) for t in index_tables(report.indices).values())
    if report.free_run:
        fr = next(iter(report.free_run.values()))
        where = "in-sample" if report.holdout == 0 else f"held-out last {report.holdout:.0%}"
        body.append(f"<h2>Free-run prediction on the commands alone ({esc(where)}, windows of {fr.horizon_s} s "
                    "re-initialised from the reference)</h2>")
        body.extend(render_html(_index_table(t)) for t in
                    index_tables({k: v.indices for k, v in report.free_run.items()}).values())
    noise = noise_lines(f)
    if noise:
        body.append("<h2>Measurement noise per channel</h2><ul class=\"notes\">"
                    + "".join(f"<li>{esc(x.strip())}</li>" for x in noise) + "</ul>")
    refs = reference_comparison(report)
    if refs:
        body.append("<h2>Hover thrust fraction vs the autopilot's own estimates</h2><ul>"
                    + "".join(f"<li>{esc(x.strip())}</li>" for x in refs) + "</ul>")
    notes = list(dict.fromkeys([*report.notes, *m.notes]))  # the mission's and the flight's notes, each once
    if notes:
        body.append("<h2>Notes</h2><ul class=\"notes\">" + "".join(f"<li>{esc(n)}</li>" for n in notes) + "</ul>")
    if figures_dir is not None and Path(figures_dir).is_dir():
        tags = _figure_tags(Path(figures_dir))
        if tags:
            body.append("<h2>Figures</h2>" + "\n".join(tags))
    return page(f"quadflow: {report.name}", "\n".join(body))


# ====================================================================== batch summary page
def _pm(v: Any, sd: Any, status: Any) -> str:
    """``value ± std`` for a reliable value, else the status word (never a number)."""
    from .report import _fmt_num

    if v is None:
        return str(status) if status else DASH
    return f"{_fmt_num(v, 4)} ± {_fmt_num(sd, 2)}" if sd is not None else _fmt_num(v, 4)


def _fleet_stats(rows: Sequence[Mapping[str, Any]], methods: Sequence[str], quantities: Sequence[str]) -> Table:
    import statistics

    from .report import _fmt_num

    missions = [r for r in rows if r.get("segment")]
    out = []
    for m in methods:
        for q in quantities:
            vals = [float(r[f"{m}.{q}"]) for r in missions if r.get(f"{m}.{q}") is not None]
            if vals:
                sd = statistics.stdev(vals) if len(vals) > 1 else None
                out.append((m, q, f"{len(vals)} / {len(missions)}", _fmt_num(statistics.fmean(vals), 5),
                            _fmt_num(sd, 3) if sd is not None else DASH, _fmt_num(min(vals), 5),
                            _fmt_num(max(vals), 5)))
            else:
                out.append((m, q, f"0 / {len(missions)}", DASH, DASH, DASH, DASH))
    return Table(title="Fleet statistics (reliable estimates only)",
                 header=("method", "quantity", "reliable / missions", "mean", "spread (SD)", "min", "max"),
                 rows=tuple(out),
                 notes=("only values whose status is identified, weak or known, from fits that converged, enter "
                        "these figures; the others are counted in the second column",))


def _short_list(items: Sequence[str], most: int) -> str:
    shown = "; ".join(items[:most])
    return shown + (f"; … {len(items) - most} more (consistency.json)" if len(items) > most else "")


def _consistency_tables(cons: Mapping[str, Any]) -> list[str]:
    """The per-vehicle consistency section of the summary page (``cons``:
    :func:`quadflow.batch.consistency.vehicle_consistency`)."""
    from .report import _fmt_num

    ns = float(cons.get("n_sigma", 2.0))
    nsig = f"{ns:g}σ"
    vehicles = list(cons.get("vehicles") or [])
    compared = [v for v in vehicles if v.get("methods")]
    single = [v for v in vehicles if not v.get("methods")]
    body = ["<h2>Consistency across flights, per vehicle</h2>",
            "<p>For each vehicle with two missions or more: per method and quantity, the missions whose value is "
            f"identified or weak from a converged fit (never unreliable or known values), their inverse-variance "
            f"weighted mean ± σ, the spread, χ²/dof about the mean, and the pairs of missions that differ by more "
            f"than {esc(nsig)} of their combined σ (√(σ<sub>a</sub>² + σ<sub>b</sub>²)). The vehicle is the "
            "log's own label (autopilot, board, frame): different airframes with the same label are grouped "
            'together. Machine-readable: <a href="consistency.json">consistency.json</a>.</p>']
    if not compared:
        body.append('<p class="notes">No vehicle has two missions or more: nothing to compare.</p>')
    for v in compared:
        trs, classes = [], []
        for m, per_q in (v.get("methods") or {}).items():
            for q, e in per_q.items():
                n = int(e.get("n", 0))
                counts = collections.Counter(str(x["status"]) for x in e.get("left_out", []))
                left = (f"{sum(counts.values())}: " + ", ".join(f"{k} {c}" for k, c in counts.most_common())
                        if counts else DASH)
                if n >= 2:
                    pairs = [f"{p['a']} vs {p['b']}: z = {p['z']:.3g}"
                             for p in sorted(e.get("disagree", []), key=lambda p: -p["z"])]
                    rel = e.get("rel_spread")
                    p_val = e.get("chi2_p")
                    cells = (m, q, f"{n} / {v['n_missions']}",
                             f"{_fmt_num(e['mean'], 5)} ± {_fmt_num(e['mean_std'], 2)}",
                             _fmt_num(e.get("spread_std"), 3),
                             f"{100 * rel:.3g} %" if rel is not None else DASH,
                             f"{100 * e['median_rel_std']:.3g} %" if e.get("median_rel_std") is not None else DASH,
                             _fmt_num(e.get("chi2_dof"), 3),
                             DASH if p_val is None else (f"{p_val:.2g}" if p_val >= 1e-16 else "< 1e-16"),
                             str(e["verdict"]),
                             f"{len(pairs)} / {e['n_pairs']} ({e['expected_false_pairs']:.2g})",
                             _short_list(pairs, 4) or DASH, left)
                else:
                    cells = (m, q, f"{n} / {v['n_missions']}", DASH, DASH, DASH, DASH, DASH, DASH,
                             str(e.get("verdict", "too few")), DASH, DASH, left)
                trs.append(cells)
                classes.append("disagree" if e.get("verdict") == "disagree" else "")
        header = ("method", "quantity", "reliable / missions", "weighted mean ± σ", "spread (SD)", "rel. spread",
                  "median rel. σ", "χ²/dof", "χ² p", "verdict", f"pairs beyond {nsig} / pairs (by chance)",
                  f"pairs beyond {nsig}, largest first", "left out: status")
        table = Table(title=f"Vehicle: {v['vehicle']} — {v['n_missions']} missions: "
                            + _short_list(list(v.get("missions", [])), 12),
                      header=header, rows=tuple(trs),
                      notes=(f"verdict: disagree when some pair differs by more than {nsig} combined; if every "
                             "mission agreed with Gaussian errors, the number in brackets is how many pairs would "
                             "be flagged on average by chance alone; the weighted mean's σ holds only when the "
                             "missions agree",
                             "χ² p: the probability of a χ² this large if the missions agree (small: the spread "
                             "exceeds what the σs allow); rel. spread against median rel. σ compares the scatter "
                             "with a typical mission's σ"))
        wrap = {header.index(f"pairs beyond {nsig}, largest first"): "pairs"}
        body.append(render_html(table, row_classes=classes, status_columns=(header.index("verdict"),),
                                column_classes=wrap))
    if single:
        body.append('<p class="notes">One mission only (not compared): '
                    + esc("; ".join(f"{v['vehicle']} ({v['missions'][0]})" for v in single)) + "</p>")
    return body


def summary_page(rows: Sequence[Mapping[str, Any]], *, settings: Any, plots: Sequence[str] = (), source: str = "",
                 ignored: Sequence[str] = (), n_ignored: int = 0, elapsed_s: float | None = None,
                 n_logs: int | None = None, consistency: Mapping[str, Any] | None = None) -> str:
    """The batch summary page: counts and settings, the missions that are not ok with their reasons, the fleet
    plots (``plots``: image paths relative to the page), the fleet statistics, the consistency across the flights
    of each vehicle (``consistency``: :func:`quadflow.batch.consistency.vehicle_consistency`; None: no section)
    and one table row per mission linking to its page (``report_html``) and report folder. ``rows`` are
    :func:`quadflow.batch.run_batch` rows."""
    from .batch.task import Outcome
    from .report import _fmt_num

    methods = list(settings.methods)
    n = len(rows)
    bad = [r for r in rows if r.get("outcome") != Outcome.OK]
    resumed = sum(1 for r in rows if r.get("resumed"))
    body = [f"<h1>quadflow batch: {esc(source or 'logs')}</h1>"]
    known = ", ".join(f"{k}={v:g}" for k, v in settings.known.items()) or "none"
    body.append(_meta_list([
        ("logs", n_logs if n_logs is not None else len({r.get('source') for r in rows})),
        ("rows (missions, and logs that could not be read)", n),
        ("ok", n - len(bad)), ("not ok", len(bad)), ("resumed from an earlier run", resumed),
        ("methods", ", ".join(methods)), ("anchors (known)", known), ("index convention", settings.convention),
        ("held out for the free run", f"{settings.holdout:.0%}"), ("settings fingerprint", settings.fingerprint()),
        ("wall time", f"{elapsed_s:.1f} s" if elapsed_s is not None else ""),
    ]))
    files = ' and <a href="consistency.json">consistency.json</a> (per vehicle)' if consistency is not None else ""
    body.append(f'<p>Files: <a href="summary.csv">summary.csv</a> (one row per mission, every column){files}. '
                "A value is shown only when its status is reliable (identified, weak or known) and its fit converged; "
                "otherwise the cell holds the status.</p>")
    if bad:
        body.append(f"<h2>Not ok ({len(bad)})</h2><ul>")
        for r in bad[:200]:
            what = f"{r.get('source')}" + (f" {r.get('mission')}" if r.get("mission") else "")
            body.append(f'<li class="err"><b>{esc(what)}</b> ({esc(r.get("outcome"))}): {esc(r.get("reason"))}</li>')
        if len(bad) > 200:
            body.append(f"<li>... and {len(bad) - 200} more (see the table)</li>")
        body.append("</ul>")
    if plots:
        body.append("<h2>Fleet plots</h2>")
        for p in plots:
            body.append(f'<figure><img alt="{esc(p)}" src="{href(p)}"><figcaption>{esc(p)}</figcaption></figure>')
    groups = ["b_over_m", "db_over_Jx", "db_over_Jy", "k_over_Jz", "Jz_over_Jx"]
    body.append("<h2>Fleet statistics</h2>")
    body.append(render_html(_fleet_stats(rows, methods, groups + ["hover_thrust", "thrust_to_weight"])))
    if consistency is not None:
        body.extend(_consistency_tables(consistency))

    header = ["#", "source", "mission", "outcome", "vehicle", "firmware", "duration s", "reference"]
    for m in methods:
        header += [f"{m} fit", f"{m} hover thrust", f"{m} vs ref %"] + [f"{m} {g}" for g in groups] + \
                  [f"{m} free-run pos RMSE m"]
    header += ["time s", "reason"]
    trs, links, classes = [], {}, []
    status_cols = [header.index(f"{m} fit") for m in methods]
    for i, r in enumerate(rows):
        ref = (f"{r.get('ref_name')} {_fmt_num(r.get('ref_value'), 4)}" if r.get("ref_value") is not None
               else DASH)
        cells = [str(i + 1), str(r.get("source", "")), str(r.get("mission") or DASH), str(r.get("outcome", "")),
                 str(r.get("vehicle") or DASH), str(r.get("firmware") or DASH),
                 _fmt_num(r.get("duration_s"), 4) if r.get("duration_s") is not None else DASH, ref]
        for m in methods:
            vs = r.get(f"{m}.hover_vs_ref_pct")
            cells += [str(r.get(f"{m}.fit") or DASH),
                      _pm(r.get(f"{m}.hover_thrust"), r.get(f"{m}.hover_thrust.std"),
                          r.get(f"{m}.hover_thrust.status")),
                      f"{vs:+.1f}" if vs is not None else DASH]
            cells += [_pm(r.get(f"{m}.{g}"), r.get(f"{m}.{g}.std"), r.get(f"{m}.{g}.status")) for g in groups]
            fr = r.get(f"{m}.freerun_pos_rmse_m")
            cells.append(_fmt_num(fr, 3) if fr is not None else DASH)
        reason = "; ".join(x for x in (str(r.get("reason") or ""),
                                       f"warning: {r['warnings']}" if r.get("warnings") else "") if x)
        cells += [_fmt_num(r.get("time_s"), 3) if r.get("time_s") is not None else DASH, reason]
        trs.append(tuple(cells))
        if r.get("report_html"):
            links[(i, 1)] = str(r["report_html"])
        if r.get("report"):
            links[(i, 2)] = str(r["report"]) + "/"
        classes.append(" ".join(c for c in ("failed" if r.get("outcome") != Outcome.OK else "",
                                            "resumed" if r.get("resumed") else "") if c))
    body.append("<h2>Missions</h2>")
    body.append(render_html(Table(title=f"{n} row(s): the source links to the mission's page, the mission to its "
                                        "report folder", header=tuple(header), rows=tuple(trs)),
                            links=links, row_classes=classes, status_columns=status_cols))
    if n_ignored:
        more = f" (first {len(ignored)})" if n_ignored > len(ignored) else ""
        body.append(f"<p class=\"notes\">{n_ignored} other file(s) under the folder are not logs and were not "
                    f"processed{esc(more)}: {esc(', '.join(ignored))}</p>")
    return page(f"quadflow batch: {source or 'logs'}", "\n".join(body))
