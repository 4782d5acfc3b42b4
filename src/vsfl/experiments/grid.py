"""`vsfl train --method a,b,... --seeds S --out DIR`: several methods' training runs in one jitted
program on one device (the thesis' grid of methods x seeds).

Each method is a group: its S seeds are the lanes of its own program (vmapped, or one after
another with `--lanes map`), exactly the program `vsfl train --method M --seeds S` runs; the
grid puts every group's chunk into ONE XLA program (`loop.grid_chunk_function`), each group from
its own iteration index, so a device call advances every run. Methods are grouped rather than
vmapped together because their iterations differ in control flow and state: a lane axis over
methods would need a `lax.switch` over the curricula, which under vmap runs every method's
branch for every lane (eight times the work for the thesis' eight), and their curriculum
states (level buffers of different sizes and kinds) do not stack. Within a group the seeds
share the control flow, so vmap batches them as `vsfl train --seeds` always has.

The grid folder holds

* `grid.json`: kind "grid", the methods in order, the vsfl version;
* one run folder per method, `DIR/<method>/`, written exactly as `vsfl train --method <method>
  --out DIR/<method>` would write it (run.json, metrics, evaluations, checkpoints): `vsfl plot`,
  `vsfl eval`, `vsfl finetune` read it as any run, and that single-method command continues it
  alone (a lane's result does not depend on the grid around it: tested on the CPU).

Runs end on their own budgets (PLR⊥ / ACCEL take about twice as many iterations): a run that is
done leaves the program, which is compiled again for the others. A resume (the same command
again, or `--resume`) continues every run from its own newest intact checkpoint.
"""

from __future__ import annotations

import json
from pathlib import Path

from vsfl import __version__
from vsfl.curriculum.registry import METHODS
from vsfl.errors import UserError
from vsfl.experiments.loop import RUN_FILE, read_run_file

GRID_FILE = "grid.json"


def parse_methods(text: str) -> list[str]:
    """"dr,sfl" -> ["dr", "sfl"]; `UserError` for an unknown or repeated method or none."""
    methods = [m.strip() for m in text.split(",") if m.strip()]
    if not methods:
        raise UserError(f"--method: no method in {text!r}; known: {', '.join(METHODS)}")
    for m in methods:
        if m not in METHODS:
            raise UserError(f"unknown method {m!r}; known: {', '.join(METHODS)}")
    repeated = sorted({m for m in methods if methods.count(m) > 1})
    if repeated:
        raise UserError(f"--method names {', '.join(repeated)} more than once")
    return methods


def run_dir_of(grid_dir: str | Path, method: str) -> Path:
    """The run folder of `method` in the grid folder."""
    return Path(grid_dir) / method


def is_grid(path: str | Path) -> bool:
    """True when `path` is a grid folder (holds grid.json)."""
    return (Path(path) / GRID_FILE).is_file()


def read_methods(grid_dir: str | Path) -> list[str]:
    """The methods of the grid in `grid_dir`, in order; `UserError` when its grid.json does not
    read or is not a grid's."""
    path = Path(grid_dir) / GRID_FILE
    data = read_run_file(path)
    methods = data.get("methods")
    if data.get("kind") != "grid" or not isinstance(methods, list) or not all(isinstance(m, str) for m in methods):
        raise UserError(f"{path}: not a grid record (kind \"grid\" with a list of methods expected)")
    return parse_methods(",".join(methods))


def check_grid_folder(grid_dir: str | Path, methods: list[str]) -> None:
    """Refuse a folder that cannot hold this grid: a file, a single run's folder, another
    grid, or a non-empty folder that is no grid."""
    grid_dir = Path(grid_dir)
    if grid_dir.exists() and not grid_dir.is_dir():
        raise UserError(f"--out {grid_dir} is a file; a grid folder is expected there (give a new or grid folder)")
    if (grid_dir / RUN_FILE).is_file():
        raise UserError(f"{grid_dir} holds a single run (run.json); give another --out for a grid of methods")
    if is_grid(grid_dir):
        stored = read_methods(grid_dir)
        if stored != methods:
            raise UserError(f"{grid_dir} holds the grid {','.join(stored)}, not {','.join(methods)}: continue it "
                            f"with `vsfl train --out {grid_dir} --resume`, or give another --out")
    elif grid_dir.exists() and any(grid_dir.iterdir()):
        raise UserError(f"{grid_dir} is not empty and holds no grid; choose another folder")


def write_grid_file(grid_dir: str | Path, methods: list[str]) -> Path:
    """Create the grid folder and its grid.json (kept as is when it exists)."""
    path = Path(grid_dir) / GRID_FILE
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"kind": "grid", "methods": methods, "vsfl_version": __version__}, indent=1) + "\n")
    return path


def expand_runs(paths: list[Path]) -> list[Path]:
    """Run folders of `paths`, each grid folder replaced by its runs that exist (in order)."""
    found: list[Path] = []
    for path in paths:
        if is_grid(path):
            found.extend(run_dir_of(path, m) for m in read_methods(path) if (run_dir_of(path, m) / RUN_FILE).is_file())
        else:
            found.append(Path(path))
    return found


__all__ = ["GRID_FILE", "check_grid_folder", "expand_runs", "is_grid", "parse_methods", "read_methods", "run_dir_of",
           "write_grid_file"]
