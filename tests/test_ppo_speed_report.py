"""The `vsfl bench train` table: ratios, the FLOP-rate fraction and the targets from hand-made
figures (the timings themselves belong to the benchmark, never to a test)."""

from vsfl.bench.train import format_report

RESULTS = {
    "ours": {"rollout_steps_per_s": 26_000.0, "update_s": 8.0, "update_flops": 640e9, "update_gflops_per_s": 80.0,
             "steps_per_s": 2_000.0, "epochs_run_in_iterations": [30.0, 12.0]},
    "baseline": {"rollout_steps_per_s": 6_500.0, "update_s": 4.0, "steps_per_s": 2_500.0},
    "matmul_gflops_per_s": 150.0, "matmul_gflops_per_s_after": 200.0,
    "load_before": [0.5, 1.0, 1.5], "load_after": [1.0, 1.0, 1.0],
}


def test_table_rows_carry_the_hand_computed_ratios():
    lines = format_report(RESULTS)
    rows = {line.split(" | ")[0].lstrip("| "): line for line in lines if line.startswith("| ")}
    assert "| 26,000 | 6,500 | 4.00x | >= 20x |" in rows["rollout (simulate + act), steps/s"]
    assert "| 8.00 | 4.00 | 0.50x speed-up |" in rows["update per 16,384-step iteration (30 epochs), s"]
    assert "| 640 GFLOP |" in rows["update FLOPs (fwd+bwd, both nets, 30 x 16,384 samples)"]
    # the yardstick is the higher of the two matmul measurements: 80 / 200 = 40%
    assert "| 80 (40%) | | | >= 70% |" in rows["update achieved GFLOP/s vs dense matmul 200 GFLOP/s"]
    assert "| 2,000 | 2,500 | 0.80x | >= 1.5x |" in rows["overall training, steps/s"]
    assert "[30.0, 12.0]" in lines[-1] and "(0.5, 1.0, 1.5)" in lines[-1]


def test_without_a_baseline_the_ratios_are_dashes():
    lines = format_report({**RESULTS, "baseline": None})
    assert any(line.startswith("| overall training, steps/s | 2,000 | - | - |") for line in lines)
