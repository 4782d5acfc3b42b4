"""Figures of training and fine-tuning runs (matplotlib, Agg backend), read from their folders.

    figures = make_plots(["runs/dr", "runs/v-sfl"], "plots/")

* `zero_shot_curves.png` (thesis Figure 5.3): success rate vs training agent-steps, one panel
  per test set, one line per training run (its mean over seeds), shaded +- one standard error
  over seeds. Seeds are interpolated onto a common step grid first (under PLR⊥ / ACCEL the seeds
  of one evaluation have spent different numbers of training steps).
* `zero_shot_box.png` (Figure 5.4): per test set, a box per run of the per-level success rates
  at the final evaluation (each level's rate averaged over seeds).
* `finetune_multi.png` (Figure 5.7): multi-task fine-tuning, success on the fine-tuning levels
  vs fine-tuning steps, one line per run (+- s.e. over seeds), plus one panel per source set.
* `finetune_critic_swap.png` (Figure 5.8): the same for runs with a swapped critic, next to the
  runs from the same sources without one.
* `finetune_single.png` (Figure 5.6): single-task fine-tuning, one panel per level, one line per
  run (mean over seeds).
* `pool_learnability.png` (V-SFL runs, ours): the pool's learnability over training: the share of
  its levels whose current success estimate is within 0.2 of alpha
  (`curriculum/vsfl_learnable_share` at each re-evaluation of the buffer B, a uniform subsample
  of the pool; mean +- s.e. over seeds), and for online runs (`--online`) the pool's size; so an
  online run and the same run on the static pool compare in one `vsfl plot` command. summary.md
  then adds its mean over training and its last value per run.
* `summary.md` / `summary.json`: the final success per set and run (mean +- s.e. over seeds);
  summary.md adds, for training runs, the mean with its 95% two-way bootstrap interval over
  seeds and levels (`bootstrap_ci`), the steps per seed and the run's wall time.

Every panel and table shows each set's headroom (`vsfl.experiments.headroom`): the random
policy's success rate (dashed line; box plots: dashed line at its mean) and the share of levels
known solvable (dotted "solvable (>=)" line), and summary.md / summary.json a "random policy"
and a "solvable (>=)" row. A run records its sets' content hashes (training: run.json
"eval"/"hashes"; fine-tuning: the levels.json snapshot); a set whose levels match no complete
headroom file, or whose runs disagree, shows "n/a" and no line.

A sweep folder (`vsfl sweep`, `read_sweep`) gives one run per method: its seeds' run folders'
eval lines together, so each method is drawn as a `vsfl train --seeds S` run would be.

Metrics that are NaN or missing (null in the JSONL) are skipped.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vsfl.errors import UserError
from vsfl.experiments import headroom as H
from vsfl.experiments.evaluate import EVAL_FILE
from vsfl.experiments.loop import RUN_FILE

RANDOM_LABEL = "random policy"
SOLVABLE_LABEL = "solvable (>=)"


@dataclasses.dataclass
class RunData:
    """One run folder: its run.json, its label and its eval lines."""

    path: Path
    info: dict
    label: str
    evals: list[dict]
    snapshot: Any = dataclasses.field(default=None, repr=False)
    """A fine-tuning run's levels (levels.json), read on first use; False when unreadable."""
    parts: list[Path] = dataclasses.field(default_factory=list)
    """The run folders merged into this one (one method of a sweep, a folder per seed); empty
    for a run read from one folder (`path`)."""

    @property
    def kind(self) -> str:
        return self.info.get("kind", "train")


def _label(info: dict) -> str:
    if info.get("kind") == "finetune":
        base = info.get("source_method") or ("scratch" if info.get("source") == "scratch" else "checkpoint")
        if info.get("critic_from"):
            base += f" + {info.get('critic_method') or 'other'} critic"
        return base
    return str(info.get("method", "run"))


def read_run(path: str | Path) -> RunData:
    """A run folder's data. Raises `UserError` when it is not a run folder or has no eval lines."""
    path = Path(path)
    if not (path / RUN_FILE).is_file():
        raise UserError(f"{path}: not a run folder (no {RUN_FILE})")
    try:
        info = json.loads((path / RUN_FILE).read_text())
    except json.JSONDecodeError as exc:
        raise UserError(f"{path / RUN_FILE}: not JSON ({exc.msg})") from None
    evals = []
    if (path / EVAL_FILE).is_file():
        for line in (path / EVAL_FILE).read_text().splitlines():
            try:
                evals.append(json.loads(line))
            except json.JSONDecodeError:
                continue  # a line cut by a kill
    if not evals:
        raise UserError(f"{path}: no evaluations yet ({EVAL_FILE} is empty or missing)")
    return RunData(path=path, info=info, label=_label(info), evals=evals)


def pending_reason(path: str | Path) -> str | None:
    """Why run folder `path` has nothing to plot yet: "has not started (no run.json)" or "no
    evaluation yet (eval.jsonl is empty or missing)"; None when it has an eval line."""
    path = Path(path)
    if not (path / RUN_FILE).is_file():
        return f"has not started (no {RUN_FILE})"
    try:
        with (path / EVAL_FILE).open() as lines:
            for line in lines:
                try:
                    json.loads(line)
                    return None
                except json.JSONDecodeError:
                    continue  # a line cut by a kill
    except OSError:
        pass
    return f"no evaluation yet ({EVAL_FILE} is empty or missing)"


def read_sweep(path: str | Path, skipped: list[tuple[Path, str]] | None = None) -> list[RunData]:
    """A sweep folder (`vsfl sweep`'s sweep.json) as one run per method: the eval lines of its
    seeds' run folders together (each line carries its seed), so that its curves are the mean
    over seeds, as for a `vsfl train --seeds S` run. A run of the sweep that has no evaluation
    yet (`pending_reason`) raises `UserError` naming it; with `skipped`, it is appended there as
    (folder, reason) instead and left out (a method none of whose runs has one is left out)."""
    from vsfl.experiments.sweep import sweep_runs

    groups: dict[str, list[RunData]] = {}
    for method, _, folder in sweep_runs(path):
        why = pending_reason(folder)
        if why is not None and skipped is not None:
            skipped.append((folder, why))
            continue
        try:
            groups.setdefault(method, []).append(read_run(folder))
        except UserError as exc:
            raise UserError(f"sweep {path}: {exc} (rerun its `vsfl sweep` command to finish it)") from None
    merged = []
    for method, runs in groups.items():
        info = dict(runs[0].info, seeds=[s for run in runs for s in run.info.get("seeds", [])])
        merged.append(RunData(path=Path(path) / method, info=info, label=runs[0].label,
                              evals=[line for run in runs for line in run.evals], parts=[r.path for r in runs]))
    return merged


def read_runs(paths: Sequence[str | Path], labels: Sequence[str] | None = None,
              skipped: list[tuple[Path, str]] | None = None) -> list[RunData]:
    """Every run, labelled (given labels, else method; repeated labels get the folder name). A
    sweep folder gives one run per method (`read_sweep`); labels then name those, in order.
    With `skipped`, a run with no evaluation yet is not an error: it is appended there as
    (folder, `pending_reason`) and left out."""
    from vsfl.experiments.sweep import is_sweep

    runs = []
    for p in paths:
        if is_sweep(p):
            runs += read_sweep(p, skipped)
        elif skipped is not None and (why := pending_reason(p)) is not None:
            skipped.append((Path(p), why))
        else:
            runs.append(read_run(p))
    if labels:
        if len(labels) != len(runs):
            raise UserError(f"{len(labels)} labels for {len(runs)} runs")
        for run, label in zip(runs, labels):
            run.label = label
    counts: dict[tuple[str, str], int] = {}
    for run in runs:
        counts[run.kind, run.label] = counts.get((run.kind, run.label), 0) + 1
    for run in runs:
        if counts[run.kind, run.label] > 1:  # a sweep's method: the sweep folder's name
            run.label = f"{run.label} ({(run.path.parent if run.parts else run.path).name})"
    return runs


def _finite(x) -> bool:
    return x is not None and isinstance(x, (int, float)) and math.isfinite(x)


def set_names(run: RunData, exclude: Sequence[str] = ()) -> list[str]:
    """The eval set names of a run, in first-seen order."""
    names: dict[str, None] = {}
    for line in run.evals:
        for key in line:
            if key.startswith("eval/") and key.endswith("/success"):
                name = key[len("eval/"):-len("/success")]
                if name not in exclude:
                    names[name] = None
    return list(names)


def lane_key(line: dict) -> tuple:
    return tuple(sorted((k, v) for k, v in line.items() if k in ("seed", "level")))


def lane_curves(run: RunData, set_name: str, where=None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per lane: (train steps, success) of `eval/<set>/success`, sorted by step, NaN skipped.
    `where(line) -> bool` selects lanes (e.g. one level of a single-task run)."""
    key = f"eval/{set_name}/success"
    lanes: dict[tuple, list[tuple[float, float]]] = {}
    for line in run.evals:
        if where is not None and not where(line):
            continue
        if _finite(line.get(key)) and _finite(line.get("train_steps")):
            lanes.setdefault(lane_key(line), []).append((float(line["train_steps"]), float(line[key])))
    curves = []
    for points in lanes.values():
        points = sorted(dict(points).items())  # one value per step (the last written)
        curves.append((np.array([p[0] for p in points]), np.array([p[1] for p in points])))
    return curves


def mean_and_se(curves: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(grid, mean, standard error) over lanes of curves interpolated onto the union of their
    steps within the range every lane covers (s.e. 0 with one lane)."""
    curves = [c for c in curves if len(c[0])]
    if not curves:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    end = min(c[0][-1] for c in curves)
    grid = np.unique(np.concatenate([c[0][c[0] <= end] for c in curves]))
    values = np.stack([np.interp(grid, x, y) for x, y in curves])
    mean = values.mean(axis=0)
    se = values.std(axis=0, ddof=1) / math.sqrt(len(curves)) if len(curves) > 1 else np.zeros_like(mean)
    return grid, mean, se


def final_level_rows(run: RunData, set_name: str) -> np.ndarray:
    """Per-level success at each lane's last evaluation: f64 [lanes, levels] (NaN where null;
    [0, 0] when the set was never evaluated)."""
    key = f"eval/{set_name}/levels"
    last: dict[tuple, dict] = {}
    for line in run.evals:
        if isinstance(line.get(key), list):
            lane = lane_key(line)
            if lane not in last or line["iteration"] >= last[lane]["iteration"]:
                last[lane] = line
    if not last:
        return np.zeros((0, 0))
    return np.array([[np.nan if v is None else v for v in line[key]] for line in last.values()], dtype=float)


def final_levels(run: RunData, set_name: str) -> np.ndarray:
    """Per-level success at each lane's last evaluation, averaged over lanes (NaN skipped)."""
    rows = final_level_rows(run, set_name)
    return np.nanmean(rows, axis=0) if rows.size else np.zeros(0)


BOOTSTRAP_DRAWS = 10_000


def bootstrap_ci(rows: np.ndarray, draws: int = BOOTSTRAP_DRAWS, level: float = 0.95, seed: int = 0) -> dict:
    """Mean success of `rows` ([seeds, levels]) and its `level` confidence interval by a
    two-way bootstrap: each draw resamples the seeds and, independently, the levels, with
    replacement, and takes the mean of the resampled grid; the interval is the draws'
    (1 - level) / 2 and (1 + level) / 2 quantiles. Levels with a NaN are left out. With one
    seed only the levels are resampled. Returns {"mean", "low", "high", "seeds", "levels"}."""
    rows = np.asarray(rows, dtype=float)
    if rows.ndim != 2 or rows.size == 0:
        return {"mean": None, "low": None, "high": None, "seeds": 0, "levels": 0}
    rows = rows[:, ~np.isnan(rows).any(axis=0)]
    seeds, levels = rows.shape
    if levels == 0:
        return {"mean": None, "low": None, "high": None, "seeds": seeds, "levels": 0}
    rng = np.random.default_rng(seed)
    seed_counts = rng.multinomial(seeds, np.full(seeds, 1.0 / seeds), size=draws).astype(float)
    level_counts = rng.multinomial(levels, np.full(levels, 1.0 / levels), size=draws).astype(float)
    means = np.einsum("bs,sl,bl->b", seed_counts, rows, level_counts) / (seeds * levels)
    low, high = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return {"mean": float(rows.mean()), "low": float(low), "high": float(high), "seeds": seeds, "levels": levels}


def final_summary(run: RunData, set_name: str) -> dict:
    """Final success of a set: mean over lanes, s.e., lanes, mean train steps."""
    key = f"eval/{set_name}/success"
    last: dict[tuple, dict] = {}
    for line in run.evals:
        if _finite(line.get(key)):
            lane = lane_key(line)
            if lane not in last or line["iteration"] >= last[lane]["iteration"]:
                last[lane] = line
    values = np.array([line[key] for line in last.values()], dtype=float)
    steps = np.array([line.get("train_steps", 0) for line in last.values()], dtype=float)
    if not len(values):
        return {"mean": None, "se": None, "lanes": 0, "train_steps": None}
    se = float(values.std(ddof=1) / math.sqrt(len(values))) if len(values) > 1 else 0.0
    return {"mean": float(values.mean()), "se": se, "lanes": len(values), "train_steps": float(steps.mean())}


# ------------------------------------------------------------------------------ headroom
def _finetune_levels(run: RunData):
    from vsfl.experiments.finetune import LEVELS_FILE
    from vsfl.experiments.testsets import read_levels

    if run.snapshot is None:
        try:
            run.snapshot = read_levels(run.path / LEVELS_FILE)
        except UserError:
            run.snapshot = False
    return run.snapshot or None


def run_headroom(run: RunData, set_name: str) -> H.Headroom | None:
    """The headroom of set `set_name` as `run` evaluated it: found by the content hash the run
    recorded (a training run's run.json; a fine-tuning run's levels.json, whose "finetune" set
    is all its levels and whose other sets are its source sets); None when none matches."""
    if run.kind != "finetune":
        hashes = (run.info.get("eval") or {}).get("hashes") or {}
        return H.for_hash(hashes.get(set_name), set_name)
    levels = _finetune_levels(run)
    whole = None if levels is None else H.for_set(levels)
    if whole is None:
        return None
    if set_name == "finetune":
        return whole
    parts = H.parts_of(levels)
    if set_name in parts:
        return H.subset(whole, parts[set_name], set_name)
    return None


def panel_headroom(runs: Sequence[RunData], set_name: str) -> dict | None:
    """`Headroom.summary()` of a set shared by every run that evaluated it, or None (no file
    matches, or the runs' levels differ)."""
    found = [run_headroom(run, set_name) for run in runs if set_name in set_names(run)]
    if not found or any(f is None for f in found):
        return None
    if len({(f.random_mean, f.solvable_share) for f in found}) != 1:
        return None
    return found[0].summary()


def _reference_lines(ax, reference: dict | None) -> None:
    """The random-policy (dashed) and solvable (dotted) lines, or a "n/a" note."""
    if reference is None:
        ax.text(0.99, 0.99, "random policy / solvable: n/a", transform=ax.transAxes, ha="right", va="top",
                fontsize=7, color="0.4")
        return
    ax.axhline(reference["random_policy"], color="0.35", linestyle="--", linewidth=1.2, label=RANDOM_LABEL)
    ax.axhline(reference["solvable"], color="0.1", linestyle=":", linewidth=1.4, label=SOLVABLE_LABEL)


# ------------------------------------------------------------------------------ figures
def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _panels(count: int, width: float = 4.2, height: float = 3.4):
    plt = _pyplot()
    columns = min(count, 3)
    rows = -(-count // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(width * columns, height * rows), squeeze=False)
    for ax in axes.flat[count:]:
        ax.set_visible(False)
    return plt, fig, list(axes.flat[:count])


def _curve_panel(ax, runs: list[RunData], set_name: str, title: str, where=None,
                 reference: dict | None = None) -> None:
    _reference_lines(ax, reference)
    for index, run in enumerate(runs):
        grid, mean, se = mean_and_se(lane_curves(run, set_name, where))
        if not len(grid):
            continue
        color = f"C{index % 10}"
        ax.plot(grid, mean, color=color, label=run.label, marker="." if len(grid) < 12 else None)
        ax.fill_between(grid, np.clip(mean - se, 0, 1), np.clip(mean + se, 0, 1), color=color, alpha=0.2)
    ax.set_title(title)
    ax.set_xlabel("training steps")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)


def _save(plt, fig, path: Path, legend_ax=None) -> Path:
    """Save and close; one figure legend from the handles of `legend_ax` (an axis or a list of
    axes, labels deduplicated)."""
    if legend_ax is not None:
        handles, labels = [], []
        for ax in legend_ax if isinstance(legend_ax, list) else [legend_ax]:
            for handle, label in zip(*ax.get_legend_handles_labels()):
                if label not in labels:
                    handles.append(handle)
                    labels.append(label)
        if handles:
            fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 4), frameon=False,
                       bbox_to_anchor=(0.5, 0.0))
            fig.tight_layout(rect=(0, 0.06 + 0.04 * ((len(labels) - 1) // 4), 1, 1))
        else:
            fig.tight_layout()
    else:
        fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_zero_shot_curves(runs: list[RunData], path: Path) -> Path:
    """Figure 5.3 (see the module docstring)."""
    names = list(dict.fromkeys(n for run in runs for n in set_names(run)))
    plt, fig, axes = _panels(len(names))
    for ax, name in zip(axes, names):
        _curve_panel(ax, runs, name, name, reference=panel_headroom(runs, name))
    fig.suptitle("zero-shot success (mean ± s.e. over seeds)")
    return _save(plt, fig, path, axes)


LEARNABLE_KEY = "curriculum/vsfl_learnable_share"
POOL_SIZE_KEY = "curriculum/vsfl_pool_size"


def metric_curves(run: RunData, key: str, refreshed_only: bool = False) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per lane (seed) of the run's metrics.jsonl (each part's, for a sweep): (train steps,
    `key`), NaN skipped; `refreshed_only`: only iterations that re-evaluated V-SFL's buffer."""
    lanes: dict[tuple, list[tuple[float, float]]] = {}
    for folder in run.parts or [run.path]:
        path = Path(folder) / "metrics.jsonl"
        if not path.is_file():
            continue
        for text in path.read_text().splitlines():
            try:
                line = json.loads(text)
            except json.JSONDecodeError:
                continue  # a line cut by a kill
            if refreshed_only and line.get("curriculum/vsfl_refreshed") != 1:
                continue
            if _finite(line.get(key)) and _finite(line.get("charts/train_steps")):
                lanes.setdefault(lane_key(line), []).append((float(line["charts/train_steps"]), float(line[key])))
    curves = []
    for points in lanes.values():
        points = sorted(dict(points).items())
        curves.append((np.array([p[0] for p in points]), np.array([p[1] for p in points])))
    return curves


def learnability_rows(runs: list[RunData]) -> list[dict]:
    """Per run with learnability records: its label, the mean over training of the pool's
    learnable share (each lane's re-evaluations averaged, then the lanes) and the mean of the
    lanes' last values; and for online runs the pool's final size (mean over lanes)."""
    rows = []
    for run in runs:
        curves = metric_curves(run, LEARNABLE_KEY, refreshed_only=True)
        if not curves:
            continue
        sizes = metric_curves(run, POOL_SIZE_KEY)
        rows.append({"run": run.label, "mean": float(np.mean([c[1].mean() for c in curves])),
                     "last": float(np.mean([c[1][-1] for c in curves])),
                     "pool_size": float(np.mean([c[1][-1] for c in sizes])) if sizes else None})
    return rows


def plot_pool_learnability(runs: list[RunData], path: Path) -> Path:
    """`pool_learnability.png` (see the module docstring)."""
    online = [run for run in runs if metric_curves(run, POOL_SIZE_KEY)]
    plt, fig, axes = _panels(2 if online else 1, width=5.0)
    for index, run in enumerate(runs):
        color = f"C{index % 10}"
        for ax, key, refreshed in ((axes[0], LEARNABLE_KEY, True), *(((axes[1], POOL_SIZE_KEY, False),)
                                                                     if run in online else ())):
            grid, mean, se = mean_and_se(metric_curves(run, key, refreshed_only=refreshed))
            if len(grid):
                ax.plot(grid, mean, color=color, label=run.label, marker="." if len(grid) < 12 else None)
                ax.fill_between(grid, mean - se, mean + se, color=color, alpha=0.2)
    axes[0].set_title("pool learnability: share within 0.2 of alpha")
    axes[0].set_ylabel("share of the pool's levels")
    axes[0].set_ylim(-0.02, 1.02)
    if online:
        from matplotlib.ticker import MaxNLocator

        axes[1].set_title("pool size (online re-grounding)")
        axes[1].set_ylabel("levels")
        axes[1].yaxis.set_major_locator(MaxNLocator(integer=True))  # a pool holds whole levels
    for ax in axes:
        ax.set_xlabel("training steps")
        ax.grid(alpha=0.3)
    fig.suptitle("the training pool over training (mean ± s.e. over seeds)")
    return _save(plt, fig, path, axes)


def plot_zero_shot_box(runs: list[RunData], path: Path) -> Path:
    """Figure 5.4 (see the module docstring)."""
    names = list(dict.fromkeys(n for run in runs for n in set_names(run)))
    plt, fig, axes = _panels(len(names), width=max(4.2, 0.7 * len(runs) + 1.5))
    for ax, name in zip(axes, names):
        data = [final_levels(run, name) for run in runs]
        kept = [(run.label, d[np.isfinite(d)]) for run, d in zip(runs, data) if len(d)]
        if kept:
            ax.boxplot([d for _, d in kept], tick_labels=[label for label, _ in kept])
            ax.tick_params(axis="x", rotation=45)
        _reference_lines(ax, panel_headroom(runs, name))
        ax.set_title(f"{name} (final, per level)")
        ax.set_ylabel("success rate")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3, axis="y")
    return _save(plt, fig, path, axes)


def plot_finetune_multi(runs: list[RunData], path: Path, title: str) -> Path:
    """Figures 5.7 / 5.8 (see the module docstring)."""
    parts = list(dict.fromkeys(n for run in runs for n in set_names(run, exclude=("finetune",))))
    names = ["finetune"] + parts
    plt, fig, axes = _panels(len(names))
    for ax, name in zip(axes, names):
        _curve_panel(ax, runs, name, "all fine-tuning levels" if name == "finetune" else name,
                     reference=panel_headroom(runs, name))
    fig.suptitle(title)
    return _save(plt, fig, path, axes)


def plot_learning_curve(run: RunData, set_name: str, path: Path, title: str, reference: dict | None) -> Path:
    """One set's success over training of one run (mean over its lanes), with the given
    random-policy and solvable lines ({"random_policy", "solvable"}; None: "n/a")."""
    plt, fig, axes = _panels(1, width=5.2, height=3.8)
    _curve_panel(axes[0], [run], set_name, title, reference=reference)
    return _save(plt, fig, path, axes)


def plot_finetune_single(runs: list[RunData], path: Path) -> Path:
    """Figure 5.6 (see the module docstring)."""
    levels = list(dict.fromkeys(line["level"] for run in runs for line in run.evals if "level" in line))
    plt, fig, axes = _panels(len(levels), width=3.6, height=3.0)
    for ax, level in zip(axes, levels):
        _curve_panel(ax, runs, "finetune", level, where=lambda line, level=level: line.get("level") == level,
                     reference=_level_headroom(runs, level))
    fig.suptitle("single-task fine-tuning (mean ± s.e. over seeds)")
    return _save(plt, fig, path, axes)


def _level_headroom(runs: Sequence[RunData], level: str) -> dict | None:
    """One level's headroom (random success; solvable 1 or 0) shared by the runs, or None."""
    values = set()
    for run in runs:
        found = run_headroom(run, "finetune")
        if found is None or level not in found.names:
            return None
        i = found.names.index(level)
        values.add((float(found.random_success[i]), float(found.solvable[i])))
    if len(values) != 1:
        return None
    random_policy, solvable = values.pop()
    return {"random_policy": random_policy, "solvable": solvable}


def summary_rows(runs: list[RunData]) -> tuple[list[str], list[dict]]:
    """(set names, one row per run: label, kind, folder, per set the final summary)."""
    names = list(dict.fromkeys(n for run in runs for n in set_names(run)))
    rows = []
    for run in runs:
        rows.append({"label": run.label, "kind": run.kind, "path": str(run.path),
                     "sets": {name: final_summary(run, name) for name in set_names(run)}})
    return names, rows


def headroom_rows(runs: list[RunData]) -> dict[str, dict | None]:
    """{set name: `panel_headroom` (random_policy, solvable, unknown, ...) or None}."""
    names = list(dict.fromkeys(n for run in runs for n in set_names(run)))
    return {name: panel_headroom(runs, name) for name in names}


def summary_markdown(runs: list[RunData]) -> str:
    """A markdown table of final success per set (rows: runs; mean ± s.e. over seeds, %), then
    a "random policy" and a "solvable (>=)" row (headroom, %; n/a without a matching file)."""
    names, rows = summary_rows(runs)
    reference = headroom_rows(runs)
    header = "| run | kind | " + " | ".join(names) + " |"
    lines = [header, "|---|---|" + "---:|" * len(names)]
    for row in rows:
        cells = []
        for name in names:
            s = row["sets"].get(name)
            cells.append("" if not s or s["mean"] is None else f"{100 * s['mean']:.1f} ± {100 * s['se']:.1f}")
        lines.append(f"| {row['label']} | {row['kind']} | " + " | ".join(cells) + " |")
    for label, key in ((RANDOM_LABEL, "random_policy"), (SOLVABLE_LABEL, "solvable")):
        cells = ["n/a" if reference[n] is None else f"{100 * reference[n][key]:.1f}" for n in names]
        lines.append(f"| {label} | headroom | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def run_wall_seconds(run: RunData) -> float | None:
    """The run's recorded wall time (timing.json's total over every process; a sweep's method:
    summed over its seeds' folders), or None."""
    from vsfl.experiments.timing import read_timing

    timings = [read_timing(path) for path in (run.parts or [run.path])]
    if any(t is None for t in timings):
        return None
    return sum(float(t.get("total_s", 0.0)) for t in timings)


def ci_markdown(runs: list[RunData]) -> str:
    """A markdown table of final success per set with its 95% bootstrap CI over seeds and
    levels (`bootstrap_ci`, %), the training steps per seed and the wall time of each run,
    then the "random policy" and "solvable (>=)" rows."""
    names, _ = summary_rows(runs)
    reference = headroom_rows(runs)
    lines = ["| run | " + " | ".join(names) + " | steps/seed | wall |", "|---|" + "---:|" * (len(names) + 2)]
    for run in runs:
        cells = []
        for name in names:
            ci = bootstrap_ci(final_level_rows(run, name))
            cells.append("" if ci["mean"] is None else
                         f"{100 * ci['mean']:.1f} [{100 * ci['low']:.1f}, {100 * ci['high']:.1f}]")
        steps = final_summary(run, names[0])["train_steps"] if names else None
        wall = run_wall_seconds(run)
        cells.append("" if steps is None else f"{steps / 1e6:.2f} M")
        cells.append("" if wall is None else f"{wall / 60:.0f} min")
        lines.append(f"| {run.label} | " + " | ".join(cells) + " |")
    for label, key in ((RANDOM_LABEL, "random_policy"), (SOLVABLE_LABEL, "solvable")):
        cells = ["n/a" if reference[n] is None else f"{100 * reference[n][key]:.1f}" for n in names]
        lines.append(f"| {label} | " + " | ".join(cells) + " | | |")
    return "\n".join(lines) + "\n"


def make_plots(paths: Sequence[str | Path], out_dir: str | Path, labels: Sequence[str] | None = None) -> list[Path]:
    """Every figure the runs allow (see the module docstring) in `out_dir`. Returns the files."""
    if not paths:
        raise UserError("give at least one run folder")
    return write_plots(read_runs(paths, labels), out_dir)


def write_plots(runs: list[RunData], out_dir: str | Path) -> list[Path]:
    """`make_plots` of runs already read (`read_runs`)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    train = [r for r in runs if r.kind == "train"]
    multi = [r for r in runs if r.kind == "finetune" and r.info.get("mode") == "multi"]
    single = [r for r in runs if r.kind == "finetune" and r.info.get("mode") == "single"]
    if train:
        written.append(plot_zero_shot_curves(train, out / "zero_shot_curves.png"))
        written.append(plot_zero_shot_box(train, out / "zero_shot_box.png"))
    learnable = [r for r in train if metric_curves(r, LEARNABLE_KEY, refreshed_only=True)]
    if learnable:
        written.append(plot_pool_learnability(learnable, out / "pool_learnability.png"))
    if multi:
        written.append(plot_finetune_multi(multi, out / "finetune_multi.png",
                                           "multi-task fine-tuning (mean ± s.e. over seeds)"))
        swapped = [r for r in multi if r.info.get("critic_from")]
        if swapped:
            sources = {r.info.get("source") for r in swapped}
            related = [r for r in multi if r in swapped or r.info.get("source") in sources]
            written.append(plot_finetune_multi(related, out / "finetune_critic_swap.png",
                                               "fine-tuning with a swapped critic"))
    if single:
        written.append(plot_finetune_single(single, out / "finetune_single.png"))
    summary = summary_markdown(runs)
    if train:
        summary += ("\nFinal success, mean and 95% bootstrap interval over seeds and levels "
                    f"({BOOTSTRAP_DRAWS:,} draws), %:\n\n" + ci_markdown(train))
    if learnable:
        summary += ("\nPool learnability (share of the pool's levels whose success estimate is within 0.2 of "
                    "alpha), %:\n\n| run | mean over training | last | pool size |\n|---|---|---|---|\n")
        for row in learnability_rows(learnable):
            size = "" if row["pool_size"] is None else f"{row['pool_size']:,.0f}"
            summary += f"| {row['run']} | {100 * row['mean']:.1f} | {100 * row['last']:.1f} | {size} |\n"
    (out / "summary.md").write_text(summary)
    names, rows = summary_rows(runs)
    (out / "summary.json").write_text(json.dumps({"sets": names, "runs": rows, "headroom": headroom_rows(runs)},
                                                 indent=1) + "\n")
    written.extend([out / "summary.md", out / "summary.json"])
    return written
