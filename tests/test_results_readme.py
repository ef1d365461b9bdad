"""The README's results section is exactly what benchmarks/run_all.py renders from the latest RESULTS.json.

Fails when the section is missing, edited by hand, or stale (RESULTS.json regenerated without updating the
README): then run ``python benchmarks/run_all.py --collect-only --write-readme``, which replaces the README's text
between the markers with the rendered section. Also fails when a figure outside the block, in the README's "What it
reaches" section, is not in RESULTS.json (a hand-typed number).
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
SECTION = "## What it reaches"
FIX = ("run `python benchmarks/run_all.py --collect-only --write-readme` (it puts "
       f"benchmarks/README_results_section.md between {BEGIN} and {END} in README.md)")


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


def test_no_hand_typed_figure_around_the_generated_block() -> None:
    """The README's "What it reaches" section is the generated block plus number-free text: a figure typed by hand
    beside the block (not in RESULTS.json) fails here, so every quoted figure comes from run_all's one run."""
    text = README.read_text(encoding="utf-8")
    if SECTION not in text:
        pytest.fail(f"README.md has no {SECTION!r} section")
    a = text.index(SECTION)
    nxt = text.find("\n## ", a + len(SECTION))
    part = text[a:nxt if nxt >= 0 else len(text)]
    assert BEGIN in part and END in part, f"the generated block ({BEGIN} ... {END}) must be in {SECTION!r}"
    outside = part[:part.index(BEGIN)] + part[part.index(END) + len(END):]
    have = _numbers(json.dumps(_results()))
    typed = sorted(x for x in _numbers(outside) if x not in have)
    assert not typed, (f"figures in README.md's {SECTION!r} outside the generated block that RESULTS.json does not "
                       f"hold: {typed[:20]}; quote them through benchmarks/run_all.py's render_readme_section")


def test_results_json_records_run_identity() -> None:
    R = _results()
    for key in ("date", "budget", "git_commit", "machine", "versions", "benchmarks", "headline"):
        assert key in R, f"RESULTS.json lacks {key!r}"
    assert R["versions"].get("numpy") and R["machine"].get("cpus")
    assert R["headline"], "RESULTS.json holds no headline figures"
