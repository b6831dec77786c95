"""Issue 16: the researcher's workflow (own problems, evaluating a design, CLI conventions) and
the outputs that were silently wrong or crashed."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from helpers import cli

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE_PROBLEM = ROOT / "examples" / "ptfe_chain.py"


def no_peak_problem(tmp_path) -> Path:
    """The example chain problem with no ``peak`` in its OptimizationSpec (documented as optional)."""
    text = EXAMPLE_PROBLEM.read_text()
    line = "        peak=lambda: PeakValue(ParticleEnergy([n - 1])),"
    assert line in text
    path = tmp_path / "no_peak_chain.py"
    path.write_text(text.replace(line, ""))
    return path


def test_optimize_a_problem_without_peak_writes_every_file_and_reports_no_peak(tmp_path):
    """Was: ``ValueError: Unknown format code 'g' for object of type 'str'`` after the files were
    written (and ``Snapshots`` never started: no series). Now the run ends, result.json holds null
    peaks (no number the run did not compute), the summary prints none, the series is written."""
    from topopt_gran.cli_optimize import compare_markdown, optimize, summary_text

    out = tmp_path / "run"
    r = optimize(str(no_peak_problem(tmp_path)), "discrete", {"n": 6, "t_end": 6e-4}, max_iter=2, out=out,
                 progress=False)
    for key in ("peak", "peak_2x", "peak_rounded", "peak_unit", "peak_quantity"):
        assert r[key] is None, key
    assert r["start"]["peak"] is None and set(r["benchmarks_peak"].values()) == {None}
    on_disk = json.loads((out / "result.json").read_text())
    assert on_disk["peak"] is None and on_disk["objective"] == pytest.approx(r["objective"])
    for f in ("design.png", "design.vtu", "convergence.png", "series/series.pvd"):
        assert (out / f).is_file(), f
    assert not (out / "energy.png").exists()  # nothing to plot: no peak quantity
    text = summary_text(r)
    assert "peak" not in text and "objective" in text
    assert "n/a" in compare_markdown({"discrete": r})
    rc, err = cli(["optimize", str(no_peak_problem(tmp_path)), "--set", "n=6", "--set", "t_end=6e-4",
                   "--max-iter", "1", "--out", str(tmp_path / "cli"), "--quiet"])
    assert rc == 0, err
