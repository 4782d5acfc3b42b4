"""`vsfl bench lanes`: the report of a hand-made result (the thesis' grid projected from the
largest lane count, the goal met or not) and bad arguments (one line, exit 2). The measurement
itself runs in the slow dry run of benchmarks/gpu_check.sh (test_gpu_check.py)."""

from __future__ import annotations

import pytest
from cli_inprocess import run

from vsfl.bench.lanes import GOAL_STEPS_PER_S, THESIS_GRID_STEPS, _result, format_report


def fake(lanes: int, rate: float) -> dict:
    return {"lanes": lanes, "devices": 1, "first_chunk_s": 40.0, "chunk_s": 1.0, "timed_chunks": 1,
            "steps_per_chunk": int(rate), "agent_steps_per_s": rate, "agent_steps_per_s_per_lane": rate / lanes}


def test_the_report_projects_the_thesis_grid_from_the_largest_lane_count():
    assert THESIS_GRID_STEPS == 720_000_000 and GOAL_STEPS_PER_S == 300_000
    result = _result([fake(24, 400_000.0), fake(1, 30_000.0), fake(8, 200_000.0)], "dr", "paper", None)
    assert [r["lanes"] for r in result["results"]] == [1, 8, 24]  # measured 24 first, shown in order
    assert result["thesis_grid"]["lanes"] == 24
    assert result["thesis_grid"]["minutes_at_least"] == pytest.approx(720e6 / 400e3 / 60)  # 30 minutes
    assert result["goal"]["met"]
    lines = format_report(result)
    assert any(line.startswith("| 24 | 1 | 40.0 | 1.00 | 400,000 | 16,667 |") for line in lines)
    assert any("at least 30 minutes" in line for line in lines) and lines[-1].endswith("met.")
    slow = _result([fake(8, 200_000.0), fake(24, 299_999.0)], "dr", "paper", None)
    assert not slow["goal"]["met"] and format_report(slow)[-1].endswith("not met.")
    without = _result([fake(8, 500_000.0)], "dr", "paper", None)
    assert not without["goal"]["met"]  # no 24-lane figure: the goal is not shown as met


@pytest.mark.parametrize(("args", "message"), [
    (["--lanes", "1,x"], "--lanes: expected comma-separated integers"),
    (["--lanes", "0,8"], "--lanes: lane counts must be >= 1"),
    (["--method", "nope"], "unknown method 'nope'"),
    (["--preset", "huge"], "unknown preset 'huge'"),
])
def test_bad_arguments_are_one_line_and_exit_2(args, message):
    result = run("bench", "lanes", *args)
    assert result.code == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0]
