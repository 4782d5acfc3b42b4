"""The pool's learnability over training: `vsfl plot` of an online run and of the same run on
the static pool draws pool_learnability.png and adds the learnability table to summary.md, from
the runs' metrics.jsonl (the re-evaluation iterations only)."""

from __future__ import annotations

import json

from vsfl.experiments import plots


def fake_run(folder, method_info: dict, shares: list[float], sizes: list[int] | None):
    folder.mkdir()
    (folder / "run.json").write_text(json.dumps({"kind": "train", "method": "v-sfl", **method_info,
                                                 "eval": {"sets": {"s": 1}, "hashes": {"s": "0123456789abcdef"}}}))
    (folder / "eval.jsonl").write_text(json.dumps({"iteration": 0, "seed": 0, "train_steps": 0, "eval/s/success": 0.1,
                                                   "eval/s/levels": [0.1]}) + "\n")
    metrics = []
    for seed in (0, 1):
        for i, share in enumerate(shares):
            for refreshed in (1, 0):  # the iteration after a re-evaluation repeats its share: not counted twice
                line = {"iteration": 2 * i + 1 - refreshed + 1, "seed": seed, "charts/train_steps": 100 * (2 * i + 2 - refreshed),
                        "curriculum/vsfl_refreshed": refreshed,
                        "curriculum/vsfl_learnable_share": share + (0.1 if seed else 0.0) if refreshed else 0.99}
                if sizes is not None:
                    line["curriculum/vsfl_pool_size"] = sizes[i]
                metrics.append(line)
    (folder / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in metrics) + '{"iteration": 9, "se')


def test_learnability_of_an_online_and_a_static_run_in_one_plot_command(tmp_path):
    online = tmp_path / "online"
    static = tmp_path / "static"
    fake_run(online, {"online": {"base_url": None}}, [0.1, 0.3, 0.5], [1000, 1010, 1030])
    fake_run(static, {}, [0.1, 0.2, 0.2], None)
    written = plots.make_plots([online, static], tmp_path / "plots", labels=["online", "static"])
    assert tmp_path / "plots" / "pool_learnability.png" in written
    rows = plots.learnability_rows(plots.read_runs([online, static], ["online", "static"]))
    assert [r["run"] for r in rows] == ["online", "static"]
    assert abs(rows[0]["mean"] - 0.35) < 1e-9 and abs(rows[0]["last"] - 0.55) < 1e-9  # seeds 0.5 and 0.6
    assert rows[0]["pool_size"] == 1030 and rows[1]["pool_size"] is None
    markdown = (tmp_path / "plots" / "summary.md").read_text()
    assert "| online | 35.0 | 55.0 | 1,030 |" in markdown
    assert "| static | 21.7 | 25.0 |  |" in markdown


def test_runs_without_learnability_records_draw_no_learnability_plot(tmp_path):
    run = tmp_path / "dr"
    fake_run(run, {}, [0.1], None)
    (run / "metrics.jsonl").write_text(json.dumps({"iteration": 1, "seed": 0, "charts/train_steps": 100}) + "\n")
    written = plots.make_plots([run], tmp_path / "plots")
    assert tmp_path / "plots" / "pool_learnability.png" not in written
    assert "Pool learnability" not in (tmp_path / "plots" / "summary.md").read_text()
