"""Benchmark rows: an aligned table on stdout and a history CSV.

    from bench.report import Report
    rep = Report("train")
    rep.row("loader, fast path", 412.0, "windows/s", vs=("training", 26.8), goal=">= 10")
    rep.finish()   # prints the table, appends the rows to $FR3D_CACHE/bench/bench.csv

A row's ``ratio`` is ``value / vs`` and ``goal`` a condition on it (``>= 10``, ``<= 1.1``); the table marks it
met or not. Every CSV row carries the time, ``git describe``, this machine's description and the dense fp32
matmul GFLOP/s measured in the same run (``bench/run.py`` measures it once and hands it to each script in
``FR3D_BENCH_MATMUL_GFLOPS``; a script run alone measures it itself), so rows of different days and machines
compare. The header is written once, when the file is new.
"""

from __future__ import annotations

import csv
import datetime as dt
import json
import operator
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

FIELDS = ["timestamp", "run_id", "git_describe", "bench", "figure", "value", "unit", "vs", "vs_value", "ratio",
          "goal", "met", "note", "matmul_gflops", "machine"]
MATMUL_ENV, RUN_ENV, DESCRIBE_ENV = "FR3D_BENCH_MATMUL_GFLOPS", "FR3D_BENCH_RUN_ID", "FR3D_GIT_DESCRIBE"
_OPS = {">=": operator.ge, "<=": operator.le, ">": operator.gt, "<": operator.lt}


def csv_path() -> Path:
    from pipeline.infra import paths

    return paths.cache_root() / "bench" / "bench.csv"


def git_describe() -> str:
    """``git describe --always --dirty`` of this checkout (``$FR3D_GIT_DESCRIBE`` when set; "unknown" without
    git). ``--no-optional-locks``: never takes the index lock of a tree others are working in."""
    if os.environ.get(DESCRIBE_ENV):
        return os.environ[DESCRIBE_ENV]
    try:
        out = subprocess.run(["git", "--no-optional-locks", "describe", "--always", "--dirty", "--tags"],
                             capture_output=True, text=True, timeout=10, cwd=Path(__file__).resolve().parents[1])
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def matmul_gflops_of_run() -> float:
    """The run's dense fp32 matmul GFLOP/s: the runner's (environment), else measured now, once per process."""
    if os.environ.get(MATMUL_ENV):
        return float(os.environ[MATMUL_ENV])
    from pipeline.infra.machine import matmul_gflops

    os.environ[MATMUL_ENV] = f"{matmul_gflops():.2f}"
    return float(os.environ[MATMUL_ENV])


def goal_met(goal: str, ratio: float | None) -> bool | None:
    """Whether ``ratio`` meets ``goal`` (``">= 10"``); None when there is no goal or no ratio."""
    parts = goal.split()
    if ratio is None or len(parts) != 2 or parts[0] not in _OPS:
        return None
    return _OPS[parts[0]](ratio, float(parts[1]))


@dataclass
class Row:
    figure: str
    value: float
    unit: str
    vs: str = ""  # what the value is compared to
    vs_value: float | None = None
    goal: str = ""  # condition on the ratio: ">= 10"
    note: str = ""

    @property
    def ratio(self) -> float | None:
        return self.value / self.vs_value if self.vs_value else None

    @property
    def met(self) -> bool | None:
        return goal_met(self.goal, self.ratio)


def _num(x: float | None) -> str:
    if x is None:
        return ""
    a = abs(x)
    if a == 0 or 0.01 <= a < 1e6:
        return f"{x:.3g}" if a < 10 else f"{x:.1f}" if a < 1000 else f"{x:.0f}"
    return f"{x:.3g}"


class Report:
    """The rows of one benchmark script (``bench``: its name in the CSV)."""

    def __init__(self, bench: str, title: str | None = None):
        self.bench, self.title = bench, title or bench
        self.rows: list[Row] = []

    def row(self, figure: str, value: float, unit: str, vs: tuple[str, float] | None = None, goal: str = "",
            note: str = "") -> Row:
        r = Row(figure, float(value), unit, *(vs or ("", None)), goal=goal, note=note)
        self.rows.append(r)
        return r

    def table(self) -> str:
        head = ["figure", "value", "unit", "vs", "ratio", "goal"]
        body = []
        for r in self.rows:
            vs = f"{r.vs} ({_num(r.vs_value)})" if r.vs else ""
            goal = r.goal + {True: " ok", False: " MISSED", None: ""}[r.met] if r.goal else ""
            body.append([r.figure, _num(r.value), r.unit, vs, _num(r.ratio), goal])
        widths = [max(len(x) for x in col) for col in zip(head, *body)]
        right = {1, 4}  # numbers

        def line(cells):
            return "  ".join(c.rjust(w) if i in right else c.ljust(w)
                             for i, (c, w) in enumerate(zip(cells, widths))).rstrip()

        out = [f"== {self.title}", line(head), line(["-" * w for w in widths])] + [line(b) for b in body]
        out += [f"   {r.figure}: {r.note}" for r in self.rows if r.note]
        return "\n".join(out)

    def finish(self, path: Path | None = None, print_table: bool = True) -> Path:
        """Print the table and append the rows to the history CSV (``path``; default :func:`csv_path`)."""
        from pipeline.infra.machine import machine_description

        if print_table:
            print(self.table(), flush=True)
        path = Path(path) if path else csv_path()
        path.parent.mkdir(parents=True, exist_ok=True)
        now = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
        common = {"timestamp": now, "run_id": os.environ.get(RUN_ENV, now), "git_describe": git_describe(),
                  "bench": self.bench, "matmul_gflops": f"{matmul_gflops_of_run():.2f}",
                  "machine": json.dumps(machine_description(), sort_keys=True)}
        new = not path.exists() or path.stat().st_size == 0
        with open(path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=FIELDS)
            if new:
                w.writeheader()
            for r in self.rows:
                w.writerow({**common, "figure": r.figure, "value": f"{r.value:.6g}", "unit": r.unit, "vs": r.vs,
                            "vs_value": "" if r.vs_value is None else f"{r.vs_value:.6g}",
                            "ratio": "" if r.ratio is None else f"{r.ratio:.6g}", "goal": r.goal,
                            "met": "" if r.met is None else str(r.met).lower(), "note": r.note})
        return path
