"""`vsfl suites`: list the frozen test suites with their level counts; draw contact sheets.

    vsfl suites                         a table: suite, present, levels, headroom file, how it is made
    vsfl suites --sheet DIR             also DIR/<suite>.png, one contact sheet per present suite
    vsfl suites --suite handmade --sheet DIR   only the named suite(s)

    vsfl suites --regenerate procedural|handmade|dr-fresh|iphyre|all [--out-dir DIR] [--count N]
                                        remake the shipped suite files (handmade: ~10 min;
                                        iphyre: needs the iphyre package, the test extra)
    vsfl suites --from-pool NAME POOL.jsonl [--out-dir DIR]
                                        freeze the accepted levels of a VLM pool as suite NAME

Each file records the command that made it (`made_by`); the headroom files beside them are made
by ``vsfl headroom``. What a suite holds and how it is read: `vsfl.generators.suites`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from vsfl.commands import simulation_only
from vsfl.errors import UserError
from vsfl.game.level import Level
from vsfl.generators import handmade as H
from vsfl.generators import suites as S

REGENERATE = ("procedural", "handmade", "dr-fresh", "iphyre", "all")


def suites(
    sheet: Annotated[Path | None, typer.Option("--sheet", metavar="DIR", help="Write one contact sheet PNG per present suite into "
                                                              "this folder.")] = None,
    suite: Annotated[list[str] | None, typer.Option("--suite", metavar="NAME", help="Only this suite (repeatable).")] = None,
    columns: Annotated[int, typer.Option(min=1, help="Contact sheet columns.")] = 10,
    tile: Annotated[int, typer.Option(min=32, help="Contact sheet tile size in pixels.")] = 150,
    regenerate: Annotated[str | None, typer.Option(help="Remake suite files: procedural, handmade, dr-fresh, iphyre or all.")] = None,
    from_pool: Annotated[tuple[str, Path] | None, typer.Option(metavar="NAME POOL", help="Freeze the accepted levels "
                                                                "of a VLM pool file as suite NAME.")] = None,
    out_dir: Annotated[Path | None, typer.Option(help="Write remade suites here instead of the package folder.")] = None,
    count: Annotated[int, typer.Option(min=1, help="Levels per procedural suite (--regenerate).")] = S.PROCEDURAL_COUNT,
) -> None:
    """List the test suites (procedural-shift, procedural-rotate, handmade, vlm-shift, vlm-rotate,
    dr-fresh, iphyre) with their level counts and headroom files, and optionally draw them; or
    remake them (--regenerate, --from-pool)."""
    from rich.console import Console
    from rich.table import Table

    from vsfl.generators.suites import list_suites, write_contact_sheet

    if regenerate is not None or from_pool is not None:
        for path in remake(regenerate, from_pool, out_dir, count):
            print(f"wrote {path}")
        return

    infos = list_suites()
    if suite:
        known = {info.name for info in infos}
        unknown = [name for name in suite if name not in known]
        if unknown:
            raise UserError(f"unknown suite {unknown[0]!r}; known: {', '.join(sorted(known))}")
        infos = [info for info in infos if info.name in suite]
    console = Console()
    table = Table(title="vsfl test suites")
    for column in ("suite", "present", "levels", "headroom", "default", "made by"):
        table.add_column(column, justify="right" if column == "levels" else "left")
    for info in infos:
        table.add_row(info.name, "yes" if info.present else "no", str(info.count) if info.present else "-",
                      _headroom_status(info.name) if info.present else "-",
                      "on request" if info.on_request else "yes", info.made_by)
    console.print(table)
    if sheet is not None:
        sheet.mkdir(parents=True, exist_ok=True)
        for info in infos:
            if not info.present:
                console.print(f"{info.name}: not present, no sheet")
                continue
            path = write_contact_sheet(info.name, sheet / f"{info.name}.png", columns=columns, tile_size=tile)
            console.print(f"wrote {path}")


def remake(regenerate: str | None, from_pool: tuple[str, Path] | None, out_dir: Path | None = None,
           count: int = S.PROCEDURAL_COUNT) -> list[Path]:
    """Write the suite files `--regenerate` and `--from-pool` ask for. Returns their paths."""
    if regenerate is not None and regenerate not in REGENERATE:
        raise UserError(f"--regenerate: expected one of {', '.join(REGENERATE)}, got {regenerate!r}")
    if regenerate in ("iphyre", "all"):
        iphyre = iphyre_entries()  # before anything is written: the iphyre package may be missing
    paths = []
    if from_pool is not None:
        paths.append(suite_from_pool(from_pool[0], Path(from_pool[1]), out_dir))
    if regenerate in ("procedural", "all"):
        paths += regenerate_procedural(out_dir, count)
    if regenerate in ("handmade", "all"):
        paths.append(regenerate_handmade(out_dir))
    if regenerate in ("dr-fresh", "all"):
        paths.append(regenerate_dr_fresh(out_dir))
    if regenerate in ("iphyre", "all"):
        paths.append(regenerate_iphyre(out_dir, iphyre))
    return paths


def iphyre_entries() -> list[dict]:
    """`vsfl.generators.suites.iphyre_entries`, a `UserError` saying what to install when the
    iphyre package is missing."""
    try:
        return S.iphyre_entries()
    except ImportError as exc:
        raise UserError(f"--regenerate iphyre: {exc} (or pip install 'vsfl[test]')") from None


def regenerate_iphyre(directory: Path | None = None, entries: list[dict] | None = None) -> Path:
    """Write the iphyre suite from the iphyre package: its 40 games, their splits, the package's
    licence, and ``pymunk_fallback`` (the 28 games the batched simulator refuses are played on
    pymunk). Returns the path."""
    from importlib.metadata import version

    import vsfl

    entries = iphyre_entries() if entries is None else entries
    splits = list(dict.fromkeys(entry["split"] for entry in entries))
    made_by = {"command": S.REGENERATE_IPHYRE, "source": f"iphyre {version('iphyre')}: iphyre.games.PARAS in GAMES "
               f"order; game i is in split FOLD_LIST[i // 10]", "vsfl_version": vsfl.__version__}
    extra = {"pymunk_fallback": True, "splits": splits, "license": S.IPHYRE_LICENSE}
    return S.write_suite("iphyre", S.IPHYRE_DESCRIPTION, made_by, entries, directory, extra=extra)


def regenerate_procedural(directory: Path | None = None, count: int = S.PROCEDURAL_COUNT) -> list[Path]:
    """Write procedural-shift and procedural-rotate (`count` levels each). Returns the paths."""
    import jax

    import vsfl

    paths = []
    for suite, seed in S.PROCEDURAL_SEEDS.items():
        made_by = {"command": S.REGENERATE_PROCEDURAL, "generator": suite, "seed": seed, "count": count,
                   "keys": "level i = generator(jax.random.fold_in(jax.random.key(seed), i))",
                   "rounding": f"coordinates rounded to {S.COORDINATE_DECIMALS} decimals",
                   "vsfl_version": getattr(vsfl, "__version__", "unknown"), "jax_version": jax.__version__}
        paths.append(S.write_suite(suite, S.PROCEDURAL_DESCRIPTIONS[suite], made_by, S.procedural_entries(suite, count),
                                 directory))
    return paths




def regenerate_dr_fresh(directory: Path | None = None, count: int = S.DR_FRESH_COUNT) -> Path:
    """Write dr-fresh (`count` levels). Returns the path."""
    import jax

    import vsfl

    made_by = {"command": S.REGENERATE_DR_FRESH, "generator": S.DR_FRESH_GENERATOR, "seed": S.DR_FRESH_SEED,
               "count": count, "keys": "level i = generator(jax.random.fold_in(jax.random.key(seed), i))",
               "rounding": f"coordinates rounded to {S.COORDINATE_DECIMALS} decimals",
               "vsfl_version": getattr(vsfl, "__version__", "unknown"), "jax_version": jax.__version__}
    return S.write_suite("dr-fresh", S.DR_FRESH_DESCRIPTION, made_by, S.dr_fresh_entries(count), directory)




def suite_from_pool(name: str, pool_path: Path, directory: Path | None = None) -> Path:
    """Freeze the accepted levels of a VLM pool file as suite `name` (levels that the fast
    backend cannot run are kept: evaluation skips them with a note). `made_by` records the
    generation settings from the pool's records and the command that regenerates the pool."""
    from vsfl.generators.vlm.pool import iter_records

    records = [r for r in iter_records(pool_path) if r.get("status") == "accepted" and r.get("level")]
    if not records:
        raise UserError(f"{pool_path}: no accepted levels to freeze")
    first = records[0]
    variant = first.get("variant")
    seed_hint = {"vlm-shift": 11, "vlm-rotate": 12}.get(name, 0)  # the seeds the shipped suites were made with
    made_by = {
        "command": (f"vsfl generate --generator vlm --template {variant} -n {len(records)} --seed {seed_hint} "
                    f"--servers 2 -o src/vsfl/data/pools/{name}.jsonl && vsfl suites --from-pool "
                    f"{name} src/vsfl/data/pools/{name}.jsonl"),
        "pool": str(Path(pool_path).name),
        **{k: first.get(k) for k in ("generator", "variant", "model", "structured", "temperature", "max_tokens",
                                     "example_name", "example_hash", "sampling", "constraints")},
        "images_sent": sum(int(r.get("images_sent") or 0) for r in records),
    }
    entries = [{"name": f"{name}-{i:03d}", "level": Level.from_dict(r["level"]), "pool_attempt": r.get("attempt")}
               for i, r in enumerate(records)]
    return S.write_suite(name, S.VLM_SUITE_DESCRIPTIONS.get(name, f"levels of pool {pool_path}"), made_by, entries,
                       directory)






def regenerate_handmade(directory: Path | None = None) -> Path:
    """Search every design and write the handmade suite file. Returns its path. Minutes."""
    import jax

    import vsfl
    from vsfl.progress import progress_bar

    entries = []
    with progress_bar(field=None, remaining=False) as bar:
        task = bar.add_task("template habits", total=len(H.DESIGNS) + 1)
        habits = H.template_habits()
        bar.advance(task)
        for design in H.DESIGNS:
            bar.update(task, description=design.name)
            entries.append(H.solve_design(design, habits))
            bar.advance(task)
    made_by = {
        "command": S.REGENERATE_HANDMADE,
        "plan_format": "[time_s, block_index]: at physics frame round(time_s * 60) the centre of blocks[block_index] "
        "is clicked, before that frame is stepped",
        "search": f"fewest clicks first (1..{H.MAX_CLICKS}), distinct eliminable blocks, strictly increasing decision "
        f"times on the policy's {H.DECISION_S:g} s grid, earliest times first; first plan that solves on the pymunk "
        "backend and on the JAX game",
        "solving_share": "share of all grid plans with min_clicks clicks that solve on pymunk (null for 3 clicks)",
        "template_habit_share": f"share of the {len(habits)} two-click action sequences that solve the template "
        "which also solve this level (pymunk)",
        "vsfl_version": vsfl.__version__, "jax_version": jax.__version__,
    }
    return S.write_suite("handmade", H.DESCRIPTION, made_by, entries, directory)


def _headroom_status(name: str) -> str:
    """"current", "stale" (the suite changed since `vsfl headroom` ran), "incomplete" or "missing"."""
    from vsfl.experiments import headroom
    from vsfl.experiments.testsets import load_level_set

    try:
        found, why = headroom.lookup(load_level_set(name, allow_pymunk=True))
    except UserError:
        return "-"
    if found is not None:
        return "current"
    return "missing" if why is None else ("stale" if "stale" in why else "incomplete")


def register(app: typer.Typer) -> None:
    app.command("suites")(suites)
    simulation_only("suites")
