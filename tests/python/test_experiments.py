"""The quick experiment profile end to end: every experiment at a tiny budget, one report."""

import os
import re
import pathlib
import subprocess
import xml.etree.ElementTree as ET

ROOT = pathlib.Path(__file__).resolve().parents[2]
BIN = pathlib.Path(os.environ.get("WAKELINE_BIN_DIR", ROOT / "target" / "debug"))


def test_quick_profile_writes_one_report_with_tables_and_figures(tmp_path):
    out = tmp_path / "quick"
    env = dict(os.environ, WAKELINE_BIN_DIR=str(BIN), OUT=str(out), RUST_LOG="warn")
    run = subprocess.run([str(ROOT / "run-experiments"), "quick"], env=env, cwd=ROOT,
                         capture_output=True, text=True, timeout=1800)
    assert run.returncode == 0, run.stderr[-4000:]
    report = (out / "report.md").read_text()
    for heading in ["## Wall time of each step", "## Table I", "### y = 250 mm", "## Task weights, y = 250 mm",
                    "Table I layout, y = 250 mm", "## Baselines, y = 250 mm", "## Sequence length, y = 250 mm",
                    "## WOA, GA and PSO on the benchmark functions"]:
        assert heading in report, heading
    assert "| y = 250 mm | by round trip | single window |" in report
    assert "w. OPT params" in report and "w. RND params" in report
    assert "mean ± std of 2 searches" in report
    assert "**all steps**" in report
    # Only y = 250 mm was run: the report says what it lacks instead of inventing it.
    assert "(no Table I runs for y = 300 mm" in report
    # Every figure the report links exists and is well-formed SVG.
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)
    assert len(links) >= 8, links
    for link in links:
        svg = out / link
        assert svg.exists(), link
        assert ET.parse(svg).getroot().tag.endswith("svg"), link
    assert (out / "figures" / "confusion-speed-fused-y250.svg").exists()
    assert (out / "figures" / "xhat-vs-x-y250.svg").exists()
    # Rerunning reuses every finished run: no run file is written again.
    files = [*out.glob("table1/*.json"), *out.glob("studies/*-seed*.json"), *out.glob("weights/final-*.json"),
             *out.glob("weights/fitness-*.jsonl")]
    runs = {p: p.stat().st_mtime_ns for p in files}
    assert len(runs) >= 10, sorted(runs)
    again = subprocess.run([str(ROOT / "run-experiments"), "quick"], env=env, cwd=ROOT,
                           capture_output=True, text=True, timeout=1800)
    assert again.returncode == 0, again.stderr[-4000:]
    assert {p: p.stat().st_mtime_ns for p in runs} == runs
