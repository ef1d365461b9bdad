"""The README's results section is exactly what benchmarks/run_all.py renders from the latest RESULTS.json.

Fails when the section is missing, edited by hand, or stale (RESULTS.json regenerated without updating the
README): then run ``python benchmarks/run_all.py`` (or ``--collect-only``) and replace the README's text between
the markers with ``benchmarks/README_results_section.md``.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
RESULTS = ROOT / "benchmarks" / "RESULTS.json"
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
NUMBER = re.compile(r"(?<![\w.])[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?")
FIX = ("run `python benchmarks/run_all.py --collect-only` and put benchmarks/README_results_section.md between "
       f"{BEGIN} and {END} in README.md")


def _section() -> str:
    text = README.read_text(encoding="utf-8")
    if BEGIN not in text or END not in text:
        pytest.fail(f"README.md has no generated results section ({BEGIN} ... {END}); {FIX}")
    a = text.index(BEGIN)
    b = text.index(END, a) + len(END)
    return text[a:b]


def _results() -> dict:
    if not RESULTS.exists():
        pytest.fail(f"{RESULTS} is missing; run `python benchmarks/run_all.py`")
    return json.loads(RESULTS.read_text(encoding="utf-8"))


def _numbers(text: str) -> set[float]:
    return {float(m) for m in NUMBER.findall(text)}


def test_readme_section_is_rendered_from_latest_results() -> None:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import run_all
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    expected = run_all.render_readme_section(_results()).strip()
    assert _section().strip() == expected, f"README results section differs from RESULTS.json's; {FIX}"


def test_every_readme_figure_is_in_results_json() -> None:
    section = _section()
    R = _results()
    # the figures: the headline block and the run's identity (date, commit, CPUs); structural digits (table
    # numbers, record lengths in the labels) must also occur in RESULTS.json to pass
    have = _numbers(json.dumps(R))
    missing = sorted(x for x in _numbers(section) if x not in have)
    assert not missing, f"README results figures not in {RESULTS.name}: {missing[:20]}; {FIX}"


def test_results_json_records_run_identity() -> None:
    R = _results()
    for key in ("date", "budget", "git_commit", "machine", "versions", "benchmarks", "headline"):
        assert key in R, f"RESULTS.json lacks {key!r}"
    assert R["versions"].get("numpy") and R["machine"].get("cpus")
    assert R["headline"], "RESULTS.json holds no headline figures"
