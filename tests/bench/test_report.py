"""bench/report.py: the benchmark table + history CSV (the machine figures it records: tests/pipeline/infra/test_machine.py)."""

from __future__ import annotations

import csv
import json

from bench.report import Report, goal_met


def test_report_prints_ratios_and_appends_history_with_one_header(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("FR3D_BENCH_MATMUL_GFLOPS", "123.4")
    monkeypatch.setenv("FR3D_GIT_DESCRIBE", "v1-test")
    path = tmp_path / "bench" / "bench.csv"
    for _ in range(2):
        rep = Report("t", "title")
        rep.row("loader", 300.0, "windows/s", vs=("training", 20.0), goal=">= 10")
        rep.row("rss", 1.2, "MB", vs=("base", 1.0), goal="<= 1.1", note="why")
        rep.row("plain", 5.0, "s")
        rep.finish(path)
    out = capsys.readouterr().out
    assert "15" in out and ">= 10 ok" in out and "<= 1.1 MISSED" in out and "rss: why" in out
    lines = path.read_text().splitlines()
    assert sum(line.startswith("timestamp,") for line in lines) == 1
    rows = list(csv.DictReader(path.open()))
    assert len(rows) == 6
    r = rows[0]
    assert (r["figure"], float(r["ratio"]), r["met"], r["git_describe"], r["matmul_gflops"]) == \
        ("loader", 15.0, "true", "v1-test", "123.40")
    assert json.loads(r["machine"])["cores"] >= 1
    assert rows[2]["ratio"] == "" and rows[2]["met"] == ""
    assert goal_met(">= 10", 9.9) is False and goal_met("", 3.0) is None
