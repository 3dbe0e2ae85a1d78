"""The shipped students' seed table: FR3D minus CUT3R-Foresight per training seed on the same windows, the gap each
closes and the paper's, checked on windows made by hand."""

from __future__ import annotations

import pandas as pd
import pytest

from pipeline.studies.ship import PAPER_ABSREL, seed_rows, seeds_section


def _windows() -> pd.DataFrame:
    rows = []
    for seq, off in (("s0", 0.0), ("s1", 0.1)):
        for start in (0, 4):
            for h, steps in (("0.2s", 1), ("1s", 5), ("2s", 10)):
                values = {"copy-last": 0.40, "oracle": 0.20,
                          "A6-shipped": 0.30, "A2-shipped": 0.32,  # seed 0: FR3D 0.02 better on every window
                          "A6-seed1": 0.31 + (0.01 if seq == "s0" else -0.01), "A2-seed1": 0.31}  # seed 1: a tie
                for method, v in values.items():
                    rows.append({"dataset": "synthetic", "split": "val", "sequence": seq, "start": start,
                                 "method": method, "horizon": h, "steps": steps, "region": "all",
                                 "metric": "abs_rel_ss", "value": v + off})
    return pd.DataFrame(rows)


def test_seed_rows_give_each_seeds_difference_with_its_interval_and_the_gaps_beside_the_papers():
    rows = seed_rows(_windows(), {0: ("A6-shipped", "A2-shipped"), 1: ("A6-seed1", "A2-seed1")})
    assert [(r["horizon"], r["seed"]) for r in rows] == [("1s", 0), ("1s", 1), ("2s", 0), ("2s", 1)]  # two longest
    s0, s1 = rows[0], rows[1]
    assert s0["mean"] == pytest.approx(-0.02) and s0["hi"] < 0 and s0["sequences"] == 2
    assert s1["mean"] == pytest.approx(0.0, abs=1e-12) and s1["lo"] < 0 < s1["hi"]
    # gap closed from the means over windows: Copy Last 0.45, Oracle 0.25 (with the per-sequence offset)
    assert s0["fr3d_closed"] == pytest.approx(0.5) and s0["foresight_closed"] == pytest.approx(0.4)
    p = PAPER_ABSREL["1s"]
    assert s0["paper_diff"] == pytest.approx(p["fr3d"] - p["foresight"])
    assert s0["paper_fr3d_closed"] == pytest.approx(0.887, abs=1e-3)  # the paper's 0.89 at 1 s
    assert rows[2]["paper_fr3d_closed"] == pytest.approx(0.667, abs=1e-3)  # and 0.67 at 2 s

    text = "\n".join(seeds_section(rows))
    assert "| val | 1s | **-0.020 [-0.020, -0.020]** | 0.50 / 0.40 |" in text
    assert "| +0.000 [-0.010, +0.010] | 0.45 / 0.45 | -0.016 | 0.89 / 0.58 |" in text
    assert len({line.count("|") for line in text.splitlines() if line.startswith("|")}) == 1
    assert seeds_section([]) == []  # no pair under test: no table


def test_horizons_the_paper_does_not_report_have_no_paper_cells():
    w = _windows()
    w["horizon"] = w["horizon"].map({"0.2s": "0.25s", "1s": "1.25s", "2s": "2.5s"})
    rows = seed_rows(w, {0: ("A6-shipped", "A2-shipped")})
    assert [r["horizon"] for r in rows] == ["1.25s", "2.5s"]
    assert "| - | - |" in "\n".join(seeds_section(rows))

