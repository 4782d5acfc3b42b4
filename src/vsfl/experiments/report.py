"""`vsfl report`: one self-contained HTML file with every figure and table that the given runs
support.

    path = write_report(["runs/dr", "sweeps/5m"], "report.html", ground=["ground-out"])

Inputs (`find_runs`): training and fine-tuning run folders (a run.json), and sweep folders: a
folder whose ``sweep.json`` lists run folders (a list of paths, or an object whose "runs" is
one; an entry may be a path or an object with a "path", "run_dir" or "out"; relative paths
are taken from the sweep folder), else every run folder beneath it. Anything else is a one-line
`UserError`.

The file holds, in this order:

* the runs and their budget: kind, method, preset, seeds, the step budget and the steps each
  run reached, scoring steps, evaluation settings, wall time and its phases (timing.json), and
  the totals;
* the figures of `vsfl plot` (`vsfl.experiments.plots.make_plots`: Figures 5.3, 5.4, 5.6, 5.7,
  5.8, whichever the runs allow) as base64 PNGs, and its tables (final success per set with
  the "random policy" and "solvable (>=)" rows, the 95% bootstrap intervals), each value
  beside the set's headroom (`vsfl.experiments.headroom`), plus a headroom table per set;
* for every V- run, its pool: file, size, content hash, and the generation records of the
  pool's levels (`vsfl.generators.vlm.pool`): the model, server, prompt variant and sampling
  that made them, with the prompt text rebuilt when the in-context example is the template;
* evaluations stored in the run folders: `vsfl eval` results (``eval-*/eval.json``, with
  per-split rows: ``--suite iphyre``) and CVaR results (``cvar-*/cvar.json`` and its figure);
* with `ground`: each `vsfl ground` output folder's figures (Figure 5.1 histograms, Figure
  4.3 t-SNE) and its comparison table (thesis §5.1).

Nothing in the file points outside it: images are ``data:`` URIs, the style is inline, there
is no script.
"""

from __future__ import annotations

import base64
import datetime
import html
import json
import tempfile
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from vsfl.errors import UserError
from vsfl.experiments import plots as P
from vsfl.experiments.loop import RUN_FILE

SWEEP_FILE = "sweep.json"

FIGURES = {
    "zero_shot_curves.png": "Figure 5.3: zero-shot success over training (mean ± s.e. over seeds)",
    "zero_shot_box.png": "Figure 5.4: per-level zero-shot success at the final evaluation",
    "pool_learnability.png": "The training pool's learnability over training: the share of its levels whose success "
                             "is within 0.2 of alpha (V-SFL), and the size of an online pool (ours)",
    "finetune_single.png": "Figure 5.6: single-task fine-tuning",
    "finetune_multi.png": "Figure 5.7: multi-task fine-tuning",
    "finetune_critic_swap.png": "Figure 5.8: fine-tuning with a swapped critic",
}
"""The files of `make_plots`, in report order, with their captions."""

GROUND_FIGURES = {
    "histogram.png": "Figure 5.1 (left): the random policy's success rate per level, every pool",
    "tsne.png": "Figure 4.3: t-SNE of the pools' scene embeddings against the test suites",
}


# ------------------------------------------------------------------------------ inputs
def _sweep_entries(sweep: Path) -> list[Path]:
    from vsfl.game import jsonfile

    data = jsonfile.read_json(sweep / SWEEP_FILE)
    entries = data.get("runs") if isinstance(data, dict) else data
    if not isinstance(entries, list):
        raise UserError(f"{sweep / SWEEP_FILE}: expected a list of run folders or an object with a 'runs' list")
    paths = []
    for i, entry in enumerate(entries):
        if isinstance(entry, dict):
            entry = entry.get("path") or entry.get("run_dir") or entry.get("out")
        if not isinstance(entry, str) or not entry:
            raise UserError(f"{sweep / SWEEP_FILE}: run entry {i} names no folder")
        path = Path(entry)
        paths.append(path if path.is_absolute() else sweep / path)
    return paths


def is_vsfl_sweep(path: Path) -> bool:
    """Whether `path` holds a `vsfl sweep` manifest (sweep.json of format vsfl-sweep/1)."""
    from vsfl.experiments.sweep import FORMAT

    if not (path / SWEEP_FILE).is_file():
        return False
    try:
        data = json.loads((path / SWEEP_FILE).read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return False
    return isinstance(data, dict) and data.get("format") == FORMAT


def report_inputs(paths: Sequence[str | Path]) -> list[Path]:
    """What `plots.read_runs` reads for `paths`: a `vsfl sweep` folder as itself (one run per
    method, its seeds together, as `vsfl plot` reads it; its runs without an evaluation are
    named, not an error), every other path as its run folders (`find_runs`)."""
    found: list[Path] = []
    for given in paths:
        path = Path(given)
        for item in [path] if is_vsfl_sweep(path) else find_runs([path]):
            if item.resolve() not in {f.resolve() for f in found}:
                found.append(item)
    return found


def folders_of(run: P.RunData) -> list[Path]:
    """The run folders behind `run`: its seeds' folders for a sweep's method, else its own."""
    return list(run.parts) or [run.path]


def find_runs(paths: Sequence[str | Path]) -> list[Path]:
    """The run folders named by `paths` (see the module docstring), each once, in order. Raises
    `UserError` for a path that is no run folder and no sweep folder, for a sweep entry that is
    not a run folder, and when there is no run at all."""
    found: list[Path] = []
    for given in paths:
        path = Path(given)
        if (path / RUN_FILE).is_file():
            runs = [path]
        elif (path / SWEEP_FILE).is_file():
            runs = _sweep_entries(path)
            for run in runs:
                if not (run / RUN_FILE).is_file():
                    raise UserError(f"{path / SWEEP_FILE} lists {run}, which is not a run folder (no {RUN_FILE})")
        elif path.is_dir():
            runs = sorted(p.parent for p in path.rglob(RUN_FILE))
            if not runs:
                raise UserError(f"{path}: not a run folder, and no {SWEEP_FILE} or run folder beneath it")
        else:
            raise UserError(f"{path}: no such run or sweep folder")
        for run in runs:
            if run.resolve() not in {f.resolve() for f in found}:
                found.append(run)
    if not found:
        raise UserError("give at least one run or sweep folder")
    return found


# ------------------------------------------------------------------------------ html pieces
def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def image_tag(png: bytes, alt: str) -> str:
    """An <img> whose source is the PNG itself (a data: URI)."""
    return f'<img alt="{_e(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode("ascii")}">'


def figure(png: bytes, caption: str) -> str:
    return f"<figure>{image_tag(png, caption)}<figcaption>{_e(caption)}</figcaption></figure>"


def table(header: Sequence[str], rows: Sequence[Sequence[Any]], numeric: Sequence[bool] | None = None,
          css: str = "") -> str:
    """An HTML table; `numeric[i]` right-aligns column i."""
    numeric = list(numeric) if numeric is not None else [False] * len(header)

    def cell(tag: str, i: int, value: Any) -> str:
        align = ' class="num"' if i < len(numeric) and numeric[i] else ""
        return f"<{tag}{align}>{_e('' if value is None else value)}</{tag}>"

    head = "".join(cell("th", i, h) for i, h in enumerate(header))
    body = "".join("<tr>" + "".join(cell("td", i, v) for i, v in enumerate(row)) + "</tr>" for row in rows)
    klass = f' class="{css}"' if css else ""
    return f"<table{klass}><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def markdown_html(text: str) -> str:
    """The pipe tables and paragraphs of a markdown text (what `plots.summary_markdown`,
    `plots.ci_markdown`, `cvar.cvar_lines` and the grounding comparison write) as HTML: a table
    per block of "|" lines (the second its alignment row), a paragraph per other block."""
    out, block = [], []

    def flush() -> None:
        if not block:
            return
        if block[0].lstrip().startswith("|"):
            cells = [[c.strip() for c in line.strip().strip("|").split("|")] for line in block]
            header, body = cells[0], cells[1:]
            numeric = [False] * len(header)
            if body and all(set(c) <= set("-: ") for c in body[0]):
                numeric = [c.endswith(":") for c in body[0]] + [False] * max(0, len(header) - len(body[0]))
                body = body[1:]
            out.append(table(header, body, numeric))
        else:
            out.append(f"<p>{_e(' '.join(line.strip() for line in block))}</p>")
        block.clear()

    for line in text.splitlines():
        if not line.strip():
            flush()
        elif block and line.lstrip().startswith("|") != block[0].lstrip().startswith("|"):
            flush()
            block.append(line)
        else:
            block.append(line)
    flush()
    return "\n".join(out)


def _pct(value: float | None, digits: int = 1) -> str:
    if value is None:
        return "n/a"
    shown = round(100 * value, digits) + 0.0  # + 0.0: a share 1 - a - b a hair below 0 shows as 0, not -0
    return f"{shown:.{digits}f}%"


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "n/a"
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.2f} h"


def _steps(value: float | None) -> str:
    return "n/a" if value is None else f"{value:,.0f}"


# ------------------------------------------------------------------------------ sections
def _last_lines(run: P.RunData) -> list[dict]:
    """Each lane's last eval line."""
    last: dict[tuple, dict] = {}
    for line in run.evals:
        lane = P.lane_key(line)
        if lane not in last or line.get("iteration", 0) >= last[lane].get("iteration", 0):
            last[lane] = line
    return list(last.values())


def run_budget(run: P.RunData) -> dict[str, Any]:
    """What a run spent: its budget (run.json "steps" per lane), the training and scoring steps
    its lanes reached (their last eval lines), the lanes, the evaluation settings and its wall
    time and phases (timing.json; None for runs before that file)."""
    from vsfl.experiments.timing import read_timing

    info = run.info
    last = _last_lines(run)
    reached = [line.get("train_steps") for line in last if P._finite(line.get("train_steps"))]
    scoring = [line.get("score_steps") for line in last if P._finite(line.get("score_steps"))]
    budget = info.get("steps")
    timings = [read_timing(folder) for folder in folders_of(run)]
    timing = None if any(t is None for t in timings) else {
        "total_s": sum(float(t.get("total_s", 0.0)) for t in timings),
        "seconds": {p: sum(float((t.get("seconds") or {}).get(p, 0.0)) for t in timings) for p in _PHASES}}
    evaluation = info.get("eval") or {}
    sets = evaluation.get("sets") or {}
    if run.kind == "finetune":
        level_set = info.get("level_set") or {}
        sets = {level_set["name"]: level_set["size"]} if "name" in level_set and "size" in level_set else {}
        method = (f"{info.get('mode', '')}-task fine-tuning from {info.get('source_method') or info.get('source')}"
                  + (f", critic from {info.get('critic_method') or info.get('critic_from')}"
                     if info.get("critic_from") else ""))
    else:
        method = info.get("method")
    return {
        "label": run.label, "kind": run.kind, "method": method,
        "path": str(run.path) if not run.parts else f"{run.path.parent} ({len(run.parts)} run folder(s))",
        "preset": info.get("preset"), "lanes": len(last),
        "seeds": info.get("seeds") if isinstance(info.get("seeds"), list) else None,
        "budget_steps": budget, "train_steps": min(reached) if reached else None,
        "score_steps": sum(scoring) if scoring else None,
        "finished": bool(budget) and bool(reached) and min(reached) >= budget,
        "eval_episodes": evaluation.get("episodes", info.get("eval_episodes")),
        "eval_sets": sets,
        "wall_s": None if timing is None else float(timing.get("total_s", 0.0)),
        "phases": None if timing is None else timing.get("seconds"),
    }


def budget_section(runs: list[P.RunData]) -> str:
    rows, totals = [], {"steps": 0.0, "lanes": 0, "wall": 0.0, "unknown_wall": 0}
    for run in runs:
        b = run_budget(run)
        seeds = ", ".join(map(str, b["seeds"])) if b["seeds"] is not None else str(b["lanes"])
        sets = ", ".join(f"{name} ({size})" for name, size in b["eval_sets"].items()) or "-"
        rows.append([b["label"], b["kind"], b["method"], b["preset"], seeds, _steps(b["budget_steps"]),
                     _steps(b["train_steps"]) + ("" if b["finished"] else " (unfinished)"), _steps(b["score_steps"]),
                     b["eval_episodes"], sets, _duration(b["wall_s"]), b["path"]])
        if b["train_steps"] is not None:
            totals["steps"] += b["train_steps"] * b["lanes"]
        totals["lanes"] += b["lanes"]
        if b["wall_s"] is None:
            totals["unknown_wall"] += 1
        else:
            totals["wall"] += b["wall_s"]
    header = ["run", "kind", "method / source", "preset", "seeds", "budget steps/seed", "steps/seed reached",
              "scoring steps (all seeds)", "eval episodes/level", "eval sets (levels)", "wall time", "folder"]
    numeric = [False, False, False, False, False, True, True, True, True, False, True, False]
    note = (f"<p>In all: {len(runs)} run(s), {totals['lanes']} seed lane(s), {totals['steps']:,.0f} training steps, "
            f"{_duration(totals['wall'])} of wall time"
            + (f" (and {totals['unknown_wall']} run(s) without a timing.json)" if totals["unknown_wall"] else "")
            + ". Wall time is timing.json's sum over every process that worked on a run (a resumed run adds up).</p>")
    phases = []
    for run in runs:
        b = run_budget(run)
        if b["phases"]:
            phases.append([b["label"]] + [_duration(b["phases"].get(p)) for p in _PHASES])
    out = "<h2>Runs and budget</h2>" + table(header, rows, numeric) + note
    if phases:
        out += ("<h3>Where the wall time went (timing.json)</h3>"
                + table(["run", *_PHASES], phases, [False] + [True] * len(_PHASES)))
    return out


_PHASES = ("setup", "first_chunk", "chunks", "first_evaluation", "evaluation", "checkpoints", "host")


def headroom_section(runs: list[P.RunData]) -> str:
    reference = P.headroom_rows(runs)
    if not reference:
        return ""
    rows = []
    for name, h in reference.items():
        if h is None:
            rows.append([name, "n/a", "n/a", "n/a", "n/a", "n/a"])
        else:
            rows.append([name, h["levels"], _pct(h["random_policy"]), _pct(h["solvable"]), _pct(h["no"]),
                         _pct(h["unknown"])])
    return ("<h2>Headroom of the evaluated sets</h2>"
            "<p>The floor and the ceiling every success rate is read against: the uniform random policy's success "
            "(500 rollouts per level) and the share of levels with a known solving plan (the reachable success is at "
            "least this), from the suites' headroom files (<code>vsfl headroom</code>). n/a: no headroom file "
            "matches the levels the runs evaluated.</p>"
            + table(["set", "levels", P.RANDOM_LABEL, P.SOLVABLE_LABEL, "unsolvable", "unknown"], rows,
                    [False, True, True, True, True, True]))


def figures_section(runs: list[P.RunData]) -> str:
    """`make_plots`' figures and tables, drawn in a temporary folder and embedded."""
    with tempfile.TemporaryDirectory(prefix="vsfl-report-") as tmp:
        written = {p.name: p for p in P.write_plots(runs, tmp)}
        parts = ["<h2>Figures</h2>"]
        drawn = [name for name in FIGURES if name in written]
        parts += [figure(written[name].read_bytes(), FIGURES[name]) for name in drawn]
        parts.append("<h2>Tables</h2><p>Final success per set, %: mean ± s.e. over seeds, then the "
                     f"{P.RANDOM_LABEL!r} and {P.SOLVABLE_LABEL!r} rows (headroom).</p>")
        parts.append(markdown_html(written["summary.md"].read_text()))
    return "\n".join(parts)


def _pool_records(path: Path, hashes: set[str]) -> tuple[list[dict], str | None]:
    """The accepted generation records of a pool file whose level is one of `hashes`, and why
    there are none (None when there are)."""
    from vsfl.generators.vlm.pool import iter_records

    if path.suffix != ".jsonl":
        return [], f"{path.name} is not a generated pool file (.jsonl): no generation records"
    if not path.is_file():
        return [], f"{path} is no longer there: no generation records"
    try:
        records = [r for r in iter_records(path) if r.get("status") == "accepted" and r.get("level_hash") in hashes]
    except (UserError, OSError, ValueError) as exc:
        return [], f"{path}: the records do not read ({exc})"
    if not records:
        return [], f"{path}: no accepted record holds one of the run's pool levels"
    return records, None


def _prompt_text(record: dict) -> str | None:
    """The generator prompt of a record, rebuilt, when its in-context example is the template;
    else None."""
    from vsfl.game.builtin import TEMPLATE_NAME, template
    from vsfl.generators.vlm.prompts import build_generator_prompt

    try:
        if record.get("example_hash") != template().stable_hash():
            return None
        prompt = build_generator_prompt(record["variant"], template(), example_name=record.get("example_name")
                                        or TEMPLATE_NAME, vision=bool(record.get("images_sent")),
                                        json_reply=bool(record.get("structured")))
    except (UserError, KeyError, TypeError):
        return None
    return prompt.text


def pool_section(runs: list[P.RunData]) -> str:
    """Per run with a pool (the V- methods): the pool and what made its levels."""
    from vsfl.experiments.testsets import read_levels
    from vsfl.experiments.train_run import POOL_SNAPSHOT

    parts = []
    for run in runs:
        pool = run.info.get("pool")
        if not isinstance(pool, dict):
            continue
        path = Path(str(pool.get("path", "")))
        try:
            snapshot = read_levels(folders_of(run)[0] / POOL_SNAPSHOT)
            hashes = {level.stable_hash() for level in snapshot.levels}
        except UserError as exc:
            snapshot, hashes = None, set()
            parts.append(f"<h3>{_e(run.label)}</h3><p>{_e(exc)}</p>")
            continue
        records, why = _pool_records(path, hashes)
        facts = [["pool file", str(path)], ["levels trained on", pool.get("size")], ["content hash", pool.get("hash")],
                 ["levels left out", len(pool.get("left_out") or [])]]
        body = table(["", ""], facts, [False, False], css="facts")
        if why:
            body += f"<p>{_e(why)}</p>"
        else:
            keys = ("generator", "model", "base_url", "variant", "structured", "temperature", "max_tokens",
                    "example_name", "sampling", "images_sent")
            made = Counter(json.dumps({k: r.get(k) for k in keys}, sort_keys=True) for r in records)
            rows = []
            for text, count in made.most_common():
                r = json.loads(text)
                rows.append([count, r["model"], r["base_url"], r["variant"], r["structured"], r["temperature"],
                             r["max_tokens"], json.dumps(r["sampling"]), r["example_name"]])
            body += (f"<p>{len(records)} of the {snapshot.size} pool levels have their generation record in "
                     f"{_e(path.name)}; they were made by:</p>"
                     + table(["levels", "model", "server", "prompt variant", "structured output", "temperature",
                              "max tokens", "sampling", "in-context example"], rows,
                             [True] + [False] * 4 + [True, True, False, False]))
            for variant, record in {r.get("variant"): r for r in records}.items():
                text = _prompt_text(record)
                if text:
                    body += (f"<details><summary>prompt of variant {_e(variant)} (rebuilt)</summary>"
                             f"<pre>{_e(text)}</pre></details>")
        parts.append(f"<h3>{_e(run.label)}</h3>{body}")
    if not parts:
        return ""
    return ("<h2>Training pools</h2><p>The level pool of each V- run (its snapshot pool.json) and, from the pool "
            "file's generation records, the model and prompt that made those levels.</p>" + "\n".join(parts))


def _eval_result_html(result: dict) -> str:
    """One `vsfl eval` result (eval.json) as a table with per-split rows and headroom."""
    rows = []
    reference = result.get("headroom") or {}
    splits = result.get("splits") or {}
    for name, summary in (result.get("summary") or {}).items():
        h = reference.get(name)
        rows.append([name, len(result["sets"][name]["levels"]), _pct(summary["mean"]), f"{100 * summary['se']:.1f}",
                     _pct(None if h is None else h["random_policy"]), _pct(None if h is None else h["solvable"])])
        for split, part in splits.get(name, {}).items():
            h = part.get("headroom")
            rows.append([f"{name} / {split}", part["levels"], _pct(part["mean"]), f"{100 * part['se']:.1f}",
                         _pct(None if h is None else h["random_policy"]), _pct(None if h is None else h["solvable"])])
    mode = "greedy" if result.get("greedy") else f"{result.get('episodes')} episodes per level"
    notes = "".join(f"<li>{_e(n)}</li>" for n in result.get("notes") or [])
    where = result.get("checkpoint")
    where = ", ".join(map(str, where)) if isinstance(where, list) else where  # a sweep's method: one per seed
    return (f"<p>checkpoint {_e(where)} ({mode}, {len(result.get('lanes') or [])} lane(s))</p>"
            + table(["set", "levels", "success", "± s.e.", P.RANDOM_LABEL, P.SOLVABLE_LABEL], rows,
                    [False, True, True, True, True, True])
            + (f"<ul>{notes}</ul>" if notes else ""))


def stored_evaluations_section(runs: list[P.RunData]) -> str:
    """The `vsfl eval` and `vsfl eval --cvar` results inside the run folders."""
    from vsfl.experiments.cvar import cvar_lines

    parts = []
    for run in runs:
        folders = folders_of(run)
        found = [path for folder in folders for path in sorted(folder.glob("eval-*/eval.json"))]
        if run.parts and (run.path.parent / "eval" / run.path.name / "eval.json").is_file():
            found.append(run.path.parent / "eval" / run.path.name / "eval.json")  # `vsfl eval SWEEP`: seeds merged
        for path in found:
            where = path.parent.name if not run.parts else str(path.parent.relative_to(run.path.parent))
            try:
                result = json.loads(path.read_text())
                parts.append(f"<h3>{_e(run.label)}: {_e(where)}</h3>" + _eval_result_html(result))
            except (OSError, ValueError, KeyError, TypeError) as exc:
                parts.append(f"<h3>{_e(run.label)}: {_e(where)}</h3><p>unreadable: {_e(exc)}</p>")
        for path in [path for folder in folders for path in sorted(folder.glob("cvar-*/cvar.json"))]:
            try:
                result = json.loads(path.read_text())
                body = markdown_html("\n".join(cvar_lines(result)))
            except (OSError, ValueError, KeyError, TypeError) as exc:
                body = f"<p>unreadable: {_e(exc)}</p>"
            png = path.parent / "cvar.png"
            if png.is_file():
                body = figure(png.read_bytes(), f"CVaR of {run.label} ({path.parent.name})") + body
            parts.append(f"<h3>{_e(run.label)}: {_e(path.parent.name)}</h3>" + body)
    if not parts:
        return ""
    return "<h2>Stored evaluations</h2>" + "\n".join(parts)


def skipped_lines(skipped: Sequence[tuple[Path, str]]) -> list[str]:
    """One line per run left out of the report for want of an evaluation (`plots.pending_reason`)."""
    return [f"{folder}: {why}" for folder, why in skipped]


def skipped_section(skipped: Sequence[tuple[Path, str]], any_run: bool) -> str:
    """The runs given (or in a sweep given) that have no evaluation yet, and why the figures and
    tables skip them; "" when there are none."""
    if not skipped:
        return ""
    items = "".join(f"<li><code>{_e(folder)}</code>: {_e(why)}</li>" for folder, why in skipped)
    rest = ("" if any_run else " No run given has an evaluation yet: there is nothing to draw; write the report "
            "again when they have one.")
    return (f"<h2>Runs without an evaluation</h2><p>{len(skipped)} run(s) have no evaluation yet (a run evaluates "
            "before its first iteration, every <code>--eval-every</code> iterations and at the end; one that has not "
            "started has none): every figure and table below is drawn from evaluations, so they skip these runs, "
            f"and a sweep's method is the mean over its seeds that have one.{rest}</p><ul>{items}</ul>")


def ground_section(folders: Sequence[str | Path]) -> str:
    """The figures and the comparison table of `vsfl ground` output folders (thesis §5.1, 4.3)."""
    parts = []
    for folder in map(Path, folders):
        if not (folder / "summary.json").is_file():
            raise UserError(f"--ground {folder}: not a `vsfl ground` output folder (no summary.json)")
        body = []
        for name, caption in GROUND_FIGURES.items():
            if (folder / name).is_file():
                body.append(figure((folder / name).read_bytes(), caption))
        for png in sorted(folder.glob("*.histogram.png")):
            pool = png.name.removesuffix(".histogram.png")
            body.append(figure(png.read_bytes(), f"Figure 5.1 (left): random-policy success per level, {pool}"))
        body.append(_ground_table(folder))
        parts.append(f"<h3>{_e(folder)}</h3>" + "\n".join(body))
    if not parts:
        return ""
    return "<h2>Grounding (thesis §5.1, Figure 4.3)</h2>" + "\n".join(parts)


def _ground_table(folder: Path) -> str:
    """The §5.1 comparison table of a `vsfl ground` folder (`grounding.run.comparison_markdown`
    of its summary.json rows: one row per pool, also for a single pool)."""
    from vsfl.grounding.run import comparison_markdown

    try:
        summary = json.loads((folder / "summary.json").read_text())
        rows = summary["comparison"]
        return markdown_html(comparison_markdown(rows, summary["rollouts_per_level"], summary["example"]["name"]))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return f"<p>{_e(folder / 'summary.json')}: no comparison rows ({_e(type(exc).__name__)}: {_e(exc)})</p>"


STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; color: #222; }
h1 { font-size: 1.6em; } h2 { border-bottom: 1px solid #ccc; margin-top: 2em; } h3 { margin-top: 1.4em; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; vertical-align: top; }
th { background: #f2f2f2; } td.num, th.num { text-align: right; }
table.facts th { display: none; }
figure { margin: 1em 0; } figure img { max-width: 100%; } figcaption { font-size: 0.9em; color: #555; }
pre { white-space: pre-wrap; background: #f7f7f7; padding: 0.6em; font-size: 0.85em; }
code { background: #f2f2f2; padding: 0 0.2em; }
"""


def render_report(paths: Sequence[str | Path], labels: Sequence[str] | None = None,
                  ground: Sequence[str | Path] = (), title: str | None = None, command: str | None = None,
                  skipped: list[tuple[Path, str]] | None = None) -> str:
    """The report's HTML (see the module docstring). The runs left out for want of an
    evaluation are named in it and, with `skipped`, appended there as (folder, reason)."""
    from vsfl import __version__

    skipped = [] if skipped is None else skipped
    runs = P.read_runs(report_inputs(paths), labels, skipped=skipped)
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    title = title or f"vsfl report: {len(runs)} run(s)"
    head = (f"<h1>{_e(title)}</h1><p>Made {_e(when)} by vsfl {_e(__version__)}"
            + (f" with <code>{_e(command)}</code>" if command else "") + ".</p>"
            "<p>Every success rate stands next to its set's floor, the uniform random policy's success "
            f"(\u201c{P.RANDOM_LABEL}\u201d), and the share of its levels known solvable "
            f"(\u201c{P.SOLVABLE_LABEL}\u201d: the reachable success is at least this).</p>")
    body = [head, skipped_section(skipped, bool(runs))]
    if runs:
        body += [budget_section(runs), figures_section(runs), headroom_section(runs), pool_section(runs),
                 stored_evaluations_section(runs)]
    body.append(ground_section(ground))
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{_e(title)}</title><style>{STYLE}</style></head><body>\n"
            + "\n".join(part for part in body if part) + "\n</body></html>\n")


def write_report(paths: Sequence[str | Path], out_file: str | Path, labels: Sequence[str] | None = None,
                 ground: Sequence[str | Path] = (), title: str | None = None, command: str | None = None,
                 skipped: list[tuple[Path, str]] | None = None) -> Path:
    """Write the report to `out_file` (atomically: a temporary file renamed over it, so a failed
    report leaves an older one whole). Returns the path; `skipped` as for `render_report`."""
    out = Path(out_file)
    if out.is_dir():
        raise UserError(f"-o {out} is a folder; give the report's file name, e.g. {out / 'report.html'}")
    text = render_report(paths, labels, ground, title, command, skipped)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(out)
    return out
