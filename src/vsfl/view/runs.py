"""Run folders and sweeps as `vsfl view` shows them, read from the files a run writes
(`vsfl.experiments.train_run`, `vsfl.experiments.finetune`):

* `RunFolder.metric_series`: training curves from metrics.jsonl (one series per lane, x the
  lane's training agent-steps, thinned to at most `max_points` points);
* `RunFolder.evaluations`: eval.jsonl per test set: the mean success of each lane at each
  evaluation, and the per-level success of every evaluation (averaged over lanes, or one lane's)
  as a levels x evaluations matrix -- the heat map;
* `RunFolder.buffer`: buffer.jsonl (`vsfl.experiments.buffer_log`): what the curriculum's buffer
  held at each evaluation, per lane, sorted by score;
* `sweep_runs`: the run folders of a sweep folder: those listed by its sweep.json, else every
  run folder beneath it (`vsfl.experiments.report.find_runs`, as `vsfl report` reads them).

Files are re-read when they change (size and modification time), so a page follows a run that
is still training.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from vsfl.errors import UserError

RUN_FILE = "run.json"
METRICS_FILE = "metrics.jsonl"
EVAL_FILE = "eval.jsonl"
SWEEP_FILE = "sweep.json"
NOT_LABELS = {"iteration", "train_steps", "score_steps", "episodes", "greedy", "score", "size"}
"""Keys of an eval or buffer line without a "/" that are not lane labels (nor are lists)."""


def _read_jsonl(path: Path) -> list[dict]:
    """The JSON-object lines of `path` ([] when absent); a torn or broken line is skipped."""
    if not path.is_file():
        return []
    out = []
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            value = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(value, dict):
            out.append(value)
    return out


def is_run_folder(path: Path) -> bool:
    return path.is_dir() and (path / RUN_FILE).is_file()


def lane_key(line: Mapping[str, Any]) -> str:
    """A lane's label as a short string: "seed 0", "seed 1 level 3"."""
    labels = {k: v for k, v in line.items() if "/" not in k and k not in NOT_LABELS and not isinstance(v, list)}
    return " ".join(f"{k} {v}" for k, v in sorted(labels.items())) or "lane"


def _thin(points: list, max_points: int) -> list:
    if len(points) <= max_points:
        return points
    stride = math.ceil(len(points) / max_points)
    kept = points[::stride]
    if kept[-1] is not points[-1]:
        kept.append(points[-1])
    return kept


class RunFolder:
    """One run folder (kind "train" or "finetune"). Raises `UserError` when `path` holds no
    readable run.json."""

    def __init__(self, rid: str, path: Path):
        from vsfl.experiments.loop import read_run_file

        self.id, self.path = rid, Path(path)
        if not is_run_folder(self.path):
            raise UserError(f"{self.path}: not a run folder (no {RUN_FILE})")
        self.record = read_run_file(self.path / RUN_FILE)
        self._cache: dict[str, tuple[tuple, list[dict]]] = {}

    @property
    def name(self) -> str:
        """The folder's name; a `vsfl sweep` run's ("seed-S") with its method's: "dr/seed-0"."""
        if re.fullmatch(r"seed-\d+", self.path.name) and self.path.parent.name:
            return f"{self.path.parent.name}/{self.path.name}"
        return self.path.name

    @property
    def kind(self) -> str:
        return str(self.record.get("kind", "train"))

    @property
    def method(self) -> str | None:
        return self.record.get("method") or self.record.get("source_method")

    def _lines(self, file: str) -> list[dict]:
        path = self.path / file
        try:
            stat = path.stat()
            key = (stat.st_size, stat.st_mtime_ns)
        except OSError:
            key = None
        cached = self._cache.get(file)
        if cached is None or cached[0] != key:
            cached = (key, _read_jsonl(path))
            self._cache[file] = cached
        return cached[1]

    def checkpoints(self) -> list[int]:
        from vsfl.ppo import checkpoint

        return checkpoint.iterations(self.path)

    def summary(self) -> dict[str, Any]:
        r = self.record
        evals = self._lines(EVAL_FILE)
        last = {}
        if evals:
            final = max(line["iteration"] for line in evals if "iteration" in line)
            lanes = [line for line in evals if line.get("iteration") == final]
            for key in sorted({k for line in lanes for k in line if k.startswith("eval/") and k.endswith("/success")}):
                values = [line[key] for line in lanes if line.get(key) is not None]
                last[key.split("/")[1]] = sum(values) / len(values) if values else None
        return {"id": self.id, "name": self.name, "path": str(self.path), "kind": self.kind, "method": self.method,
                "preset": r.get("preset"), "seeds": r.get("seeds"), "steps": r.get("steps"), "mode": r.get("mode"),
                "source": r.get("source"), "pool": r.get("pool"), "eval": r.get("eval"),
                "curriculum": r.get("curriculum"), "checkpoints": self.checkpoints(),
                "metric_lines": len(self._lines(METRICS_FILE)), "evaluations": len({line.get("iteration") for line in evals}),
                "final_success": last, "has_buffer": (self.path / "buffer.jsonl").is_file() and
                bool(self._lines("buffer.jsonl"))}

    # ------------------------------------------------------------------------ training curves
    def metric_names(self) -> list[str]:
        names: set[str] = set()
        for line in self._lines(METRICS_FILE):
            names.update(k for k, v in line.items() if "/" in k and (isinstance(v, (int, float)) or v is None))
        return sorted(names)

    def metric_series(self, name: str, max_points: int = 400) -> dict[str, Any]:
        """{name, x: "charts/train_steps", series: [{lane, points: [[x, y], ...]}]} for metric
        `name`; lines where it is null (e.g. a loss in an iteration that only scored) are left
        out. Raises `UserError` for a metric the run does not have."""
        if name not in self.metric_names():
            raise UserError(f"{self.name}: no metric {name!r}")
        by_lane: dict[str, list] = {}
        for line in self._lines(METRICS_FILE):
            y = line.get(name)
            if y is None:
                continue
            x = line.get("charts/train_steps", line.get("iteration"))
            by_lane.setdefault(lane_key(line), []).append([x, y])
        return {"name": name, "x": "charts/train_steps",
                "series": [{"lane": lane, "points": _thin(points, max_points)} for lane, points in by_lane.items()]}

    # ------------------------------------------------------------------------ evaluations
    def evaluations(self) -> dict[str, Any]:
        """Per test set: ``{"set", "levels": n, "evals": [{iteration, train_steps, lanes:
        {lane: success}, mean}], "lanes": [...], "matrix": {lane or "mean": levels x evals}}``;
        train_steps is the mean over the lanes."""
        lines = self._lines(EVAL_FILE)
        sets = sorted({k.split("/")[1] for line in lines for k in line if k.startswith("eval/") and k.endswith("/success")})
        iterations = sorted({int(line["iteration"]) for line in lines if "iteration" in line})
        by_iteration: dict[int, list[dict]] = {it: [] for it in iterations}
        for line in lines:
            if "iteration" in line:
                by_iteration[int(line["iteration"])].append(line)
        out = []
        for name in sets:
            success_key, levels_key = f"eval/{name}/success", f"eval/{name}/levels"
            evals, lanes_seen = [], []
            per_lane_levels: dict[str, list[list[float] | None]] = {}
            for e, it in enumerate(iterations):
                at = [line for line in by_iteration[it] if success_key in line]
                lanes = {lane_key(line): line[success_key] for line in at}
                for lane in lanes:
                    if lane not in lanes_seen:
                        lanes_seen.append(lane)
                steps = [line["train_steps"] for line in at if isinstance(line.get("train_steps"), (int, float))]
                values = [v for v in lanes.values() if v is not None]
                evals.append({"iteration": it, "train_steps": sum(steps) / len(steps) if steps else None,
                              "lanes": lanes, "mean": sum(values) / len(values) if values else None})
                for line in at:
                    per_lane_levels.setdefault(lane_key(line), [None] * len(iterations))
                    per_lane_levels[lane_key(line)][e] = line.get(levels_key)
            size = max((len(v) for rows in per_lane_levels.values() for v in rows if v), default=0)
            matrices = {lane: _matrix([rows], size) for lane, rows in per_lane_levels.items()}
            matrices["mean"] = _matrix(list(per_lane_levels.values()), size)
            out.append({"set": name, "levels": size, "evals": evals, "lanes": lanes_seen, "matrix": matrices})
        return {"iterations": iterations, "sets": out}

    # ------------------------------------------------------------------------ buffer
    def buffer(self) -> dict[str, Any]:
        """What the buffer held at each recorded evaluation: ``{"snapshots": [{iteration,
        train_steps, lane, score, size, mean_score, entries: [{score, pool_index | hash,
        success?, staleness?}] sorted by score, highest first}]}``."""
        snapshots = []
        for line in self._lines("buffer.jsonl"):
            scores = line.get("scores") or []
            refs = line.get("pool_indices") if "pool_indices" in line else line.get("hashes") or []
            ref_key = "pool_index" if "pool_indices" in line else "hash"
            entries = []
            for k, (score, ref) in enumerate(zip(scores, refs)):
                entry = {"score": score, ref_key: ref}
                for extra in ("success", "staleness"):
                    if isinstance(line.get(extra), list) and k < len(line[extra]):
                        entry[extra] = line[extra][k]
                entries.append(entry)
            entries.sort(key=lambda e: -math.inf if e["score"] is None else -e["score"])
            known = [s for s in scores if s is not None]
            snapshots.append({"iteration": line.get("iteration"), "train_steps": line.get("train_steps"),
                              "lane": lane_key(line), "score": line.get("score"), "size": line.get("size", len(scores)),
                              "mean_score": sum(known) / len(known) if known else None, "entries": entries})
        return {"snapshots": snapshots}


def _matrix(lanes_rows: list[list[list[float] | None]], size: int) -> list[list[float | None]]:
    """levels x evaluations: the mean over lanes of each level's success (None where missing)."""
    if not lanes_rows:
        return []
    evals = len(lanes_rows[0])
    out = []
    for level in range(size):
        row = []
        for e in range(evals):
            values = [rows[e][level] for rows in lanes_rows if rows[e] is not None and level < len(rows[e])
                      and rows[e][level] is not None]
            row.append(sum(values) / len(values) if values else None)
        out.append(row)
    return out


def sweep_runs(path: Path) -> tuple[list[Path], dict[str, Any], list[str]]:
    """The run folders of sweep folder `path` (`vsfl.experiments.report.find_runs`: those its
    sweep.json lists, else every run folder beneath it), its sweep.json (or {}), and the runs a
    `vsfl sweep` manifest lists that have not started (no run.json yet; left out of the first
    list). Raises `UserError` when it lists or holds none."""
    from vsfl.experiments.report import find_runs, is_vsfl_sweep
    from vsfl.experiments.sweep import sweep_runs as manifest_runs

    not_started: list[str] = []
    try:
        if is_vsfl_sweep(path):
            runs = []
            for method, seed, folder in manifest_runs(path):
                (runs if (folder / RUN_FILE).is_file() else not_started).append(
                    folder if (folder / RUN_FILE).is_file() else f"{method}/seed-{seed}")
        else:
            runs = find_runs([path])
    except UserError as exc:
        raise UserError(f"{path}: not a pool, suite, run or sweep folder ({exc})") from None
    meta: Any = {}
    if (path / SWEEP_FILE).is_file():
        try:
            meta = json.loads((path / SWEEP_FILE).read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            meta = {}
    return runs, dict(meta) if isinstance(meta, Mapping) else {"runs": meta}, not_started
