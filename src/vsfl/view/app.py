"""The data behind `vsfl view`: what each command-line argument is, and the JSON API the pages
read (`App.handle`; served by `vsfl.view.server`).

An argument is (`App.add`):

* a pool file ``*.jsonl`` (or its log ``*.log.jsonl``) -> a pool: gallery and attempt log;
* a ``vsfl-suite/1`` file, or a suite name (`vsfl suites`) -> a suite;
* another ``*.json`` file of levels (one, a list, or ``{"levels": [...]}``) -> a level list;
* a folder holding run.json -> a run; its pool snapshot, test sets, buffer levels and (online
  V-SFL) the levels added to its pool online become collections of their own when the run page
  is first read (the last followed as the run adds more);
* any other folder -> a sweep: the runs its sweep.json lists, else every run folder below it.

Anything else is a `UserError` (one line): a missing path, a file or folder that is none of
these. With no argument: the shipped default pool and every present suite.

Endpoints (GET; JSON unless said; errors are ``{"error": "..."}`` with status 400 or 404):

    /api/items                                   every collection, run and sweep
    /api/collection/C                            summary and one row per level (`levels.Collection.row`)
    /api/collection/C/log                        the attempt log and its counts by status and reason
    /api/collection/C/level/I                    one level: row, I-PHYRE JSON, known plans, runs to play it,
                                                 whether the batched simulator runs it (else why not),
                                                 and for a level added online its provenance
    /api/collection/C/level/I/picture.png?size=N the level drawn (PNG; thumbnails with size=160)
    /api/replay?collection=C&level=I&plan=JSON   a replay of a click plan
    /api/replay?collection=C&level=I&run=R&checkpoint=K&lane=L&greedy=0|1&seed=S
                                                 a replay of a policy episode
    /api/replay/P/frame/K.png                    frame K of replay P (PNG)
    /api/replay/P/replay.gif                     replay P as an animated GIF (a download)
    /api/run/R                                   summary, metric names, test sets and their collections
    /api/run/R/metric?name=M                     one training curve per lane
    /api/run/R/evaluations                       zero-shot success per set over training; heat maps
    /api/run/R/buffer                            what the curriculum's buffer held at each evaluation
    /api/sweep/W                                 the runs of a sweep with their last success per set,
                                                 and those of its sweep.json that had not started
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

from vsfl.errors import UserError
from vsfl.view import levels as L
from vsfl.view.replays import ReplayStore, png_bytes
from vsfl.view.runs import RunFolder, is_run_folder, sweep_runs

THUMBNAIL_SIZE = 160
MAX_PICTURE = 1200


class NotFound(UserError):
    """An API path or object that does not exist (HTTP 404)."""


def clean_json(value: Any) -> Any:
    """`value` with every non-finite float replaced by None (the page parses strict JSON)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): clean_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [clean_json(v) for v in value]
    return value


class App:
    """The collections, runs and sweeps named on the command line (see the module docstring)."""

    def __init__(self, specs: Sequence[str] = (), ground: Sequence[Path] = ()):
        self.measures = L.suite_measures(ground)
        self.collections: dict[str, L.Collection] = {}
        self.runs: dict[str, RunFolder] = {}
        self.sweeps: dict[str, dict[str, Any]] = {}
        self.replays = ReplayStore()
        self._derived: dict[str, dict[str, Any]] = {}
        self._float32_hashes: dict[str, list[str | None]] = {}
        self._online_keys: dict[str, tuple | None] = {}  # run id -> online_pool.jsonl's (size, mtime) when read
        self._lock = threading.RLock()
        if specs:
            for spec in specs:
                self.add(spec)
        else:
            self.add_defaults()

    # ------------------------------------------------------------------------ what is shown
    def _next_id(self, prefix: str, table: dict) -> str:
        return f"{prefix}{len(table)}"

    def _register(self, make: Callable[[str], L.Collection]) -> L.Collection:
        with self._lock:
            collection = make(self._next_id("c", self.collections))
            if collection.kind not in ("pool", "suite"):  # a run's copy of a pool or suite given: that one
                for other in self.collections.values():
                    if other.kind in ("pool", "suite") and other.size == collection.size \
                            and other.hashes == collection.hashes:
                        return other
            self.collections[collection.id] = collection
            return collection

    def add_defaults(self) -> None:
        from vsfl.experiments.testsets import default_pool_path
        from vsfl.generators.suites import list_suites

        self.add(str(default_pool_path()))
        for info in list_suites():
            if info.present:
                self.add(info.name)

    def add(self, spec: str) -> str:
        """Add what `spec` names (module docstring); returns its id. Raises `UserError`."""
        path = Path(spec)
        if path.is_file():
            if path.suffix == ".jsonl":
                return self._register(lambda cid: L.pool_collection(cid, path, self.measures)).id
            if path.suffix == ".json":
                if L.is_suite_file(path):
                    return self._register(lambda cid: L.suite_collection(cid, str(path), self.measures)).id
                return self._register(lambda cid: L.levels_collection(cid, path, self.measures)).id
            raise UserError(f"{spec}: not a pool (.jsonl), suite or level file (.json), run or sweep folder")
        if path.is_dir():
            if is_run_folder(path):
                return self._add_run(path)
            runs, meta, not_started = sweep_runs(path)
            with self._lock:
                wid = self._next_id("w", self.sweeps)
                self.sweeps[wid] = {"id": wid, "name": path.name or str(path), "path": str(path), "meta": meta,
                                    "runs": [self._add_run(run) for run in runs], "not_started": not_started}
            return wid
        if path.suffix in (".json", ".jsonl") or "/" in spec or "\\" in spec:
            raise UserError(f"{spec}: no such file or folder")
        try:
            return self._register(lambda cid: L.suite_collection(cid, spec, self.measures)).id
        except UserError as exc:
            raise UserError(f"{spec}: no such file or folder, and not a suite ({exc})") from None

    def _add_run(self, path: Path) -> str:
        with self._lock:
            resolved = path.resolve()
            for rid, run in self.runs.items():
                if run.path.resolve() == resolved:
                    return rid
            rid = self._next_id("r", self.runs)
            self.runs[rid] = RunFolder(rid, path)
            return rid

    def items(self) -> dict[str, Any]:
        return {"collections": [{"id": c.id, "kind": c.kind, "name": c.name, "path": c.path, "levels": c.size,
                                 "meta": c.meta, "has_log": c.log_path is not None} for c in self.collections.values()],
                "runs": [r.summary() for r in self.runs.values()],
                "sweeps": [{k: v for k, v in s.items() if k != "meta"} for s in self.sweeps.values()]}

    def collection(self, cid: str) -> L.Collection:
        found = self.collections.get(cid)
        if found is None:
            raise NotFound(f"no collection {cid!r}")
        return found

    def run(self, rid: str) -> RunFolder:
        found = self.runs.get(rid)
        if found is None:
            raise NotFound(f"no run {rid!r}")
        return found

    # ------------------------------------------------------------------------ a run's collections
    def run_collections(self, run: RunFolder) -> dict[str, Any]:
        """The run's pool snapshot, test sets, buffer levels and levels added online as
        collections (made on first use; the online ones made again when online_pool.jsonl
        changes, under the same id): {"pool": id or None, "sets": {set name: id}, "buffer": id
        or None, "online": id or None, "notes": [...]}."""
        with self._lock:
            if run.id in self._derived:
                derived = self._derived[run.id]
                buffer_file = run.path / "buffer_levels.jsonl"
                if derived["buffer"] is None and buffer_file.is_file() and buffer_file.stat().st_size:
                    derived["buffer"] = self._register(
                        lambda cid: L.buffer_collection(cid, run.name, buffer_file, self.measures)).id
                self._refresh_online(run, derived)
                return derived
            notes: list[str] = []
            pool_id = self._original_pool(run)
            for file in () if pool_id else ("pool.json", "levels.json"):
                if (run.path / file).is_file():
                    try:
                        pool_id = self._register(lambda cid, f=file: L.levels_collection(
                            cid, run.path / f, self.measures, kind="run-pool",
                            name=f"{run.name}: {'training pool' if f == 'pool.json' else 'fine-tuning levels'}")).id
                    except UserError as exc:
                        notes.append(str(exc))
                    break
            sets = self._eval_set_collections(run, pool_id, notes)
            buffer_id = None
            buffer_file = run.path / "buffer_levels.jsonl"
            if buffer_file.is_file() and buffer_file.stat().st_size:
                try:
                    buffer_id = self._register(
                        lambda cid: L.buffer_collection(cid, run.name, buffer_file, self.measures)).id
                except UserError as exc:
                    notes.append(str(exc))
            self._derived[run.id] = {"pool": pool_id, "sets": sets, "buffer": buffer_id, "online": None, "notes": notes}
            self._refresh_online(run, self._derived[run.id])
            return self._derived[run.id]

    def _refresh_online(self, run: RunFolder, derived: dict[str, Any]) -> None:
        """(Re)make the collection of the levels added to `run`'s pool online when its
        online_pool.jsonl has changed since it was last read (`levels.online_collection`)."""
        from vsfl.experiments.online_files import ADDED_FILE

        try:
            stat = (run.path / ADDED_FILE).stat()
            key: tuple | None = (stat.st_size, stat.st_mtime_ns)
        except OSError:
            key = None
        if run.id in self._online_keys and self._online_keys[run.id] == key:
            return
        self._online_keys[run.id] = key
        cid = derived["online"] or self._next_id("c", self.collections)
        try:
            made = L.online_collection(cid, run.name, run.path, self.measures, meta={"run": run.id, "run_name": run.name})
        except UserError as exc:
            derived["notes"].append(str(exc))
            return
        if made is not None:
            self.collections[cid] = made
            derived["online"] = cid

    def _original_pool(self, run: RunFolder) -> str | None:
        """The pool file a V- run trained on (run.json's pool path), as a pool collection (its
        records, log and scores), when it still holds exactly the levels of the run's pool.json
        snapshot; else None (the snapshot is shown instead)."""
        where = (run.record.get("pool") or {}).get("path")
        snapshot = run.path / "pool.json"
        if not where or not str(where).endswith(".jsonl") or not Path(where).is_file() or not snapshot.is_file():
            return None
        try:
            digests = L.levels_collection("", snapshot, self.measures).hashes
            for c in self.collections.values():
                if c.kind == "pool" and c.size == len(digests) and c.hashes == digests:
                    return c.id
            pool = L.pool_collection("", Path(where), self.measures)
        except UserError:
            return None
        if pool.hashes != digests:
            return None
        return self._register(lambda cid: dataclasses.replace(pool, id=cid)).id

    def _eval_set_collections(self, run: RunFolder, pool_id: str | None, notes: list[str]) -> dict[str, str]:
        from vsfl.experiments.testsets import content_hash, load_level_set

        evaluation = run.record.get("eval") or {}
        if run.kind == "finetune":
            if pool_id is None:
                return {}
            pool = self.collections[pool_id]
            out = {"finetune": pool_id}
            for part in sorted({n.split("/", 1)[0] for n in pool.names if "/" in n}):
                index = [i for i, n in enumerate(pool.names) if n.startswith(part + "/")]
                out[part] = self._register(lambda cid, index=index, part=part: L.Collection(
                    id=cid, kind="run-pool", name=f"{run.name}: {part}", path=pool.path,
                    names=[pool.names[i] for i in index], levels=[pool.levels[i] for i in index],
                    info=[pool.info[i] for i in index], measures=self.measures)).id
            return out
        hashes = evaluation.get("hashes") or {}
        specs = list(evaluation.get("levels") or [])
        out = {}
        for name in (evaluation.get("sets") or {}):
            found = _suite_levels(name)
            for spec in [] if found is not None else [name, *specs]:
                try:
                    level_set = load_level_set(spec)
                except UserError:
                    continue
                if level_set.name == name:
                    found = list(zip(level_set.names, level_set.levels))
                    break
            if found is None:
                notes.append(f"test set {name}: its levels cannot be found any more; the heat map shows level positions")
                continue
            if hashes.get(name) and content_hash([lv for _, lv in found]) != hashes[name]:
                notes.append(f"test set {name}: its levels changed since the run (hash {hashes[name]}, now "
                             f"{content_hash([lv for _, lv in found])}); the heat map shows level positions")
                continue
            digests = [lv.stable_hash() for _, lv in found]
            existing = next((c for c in self.collections.values() if c.size == len(digests) and c.hashes == digests),
                            None)
            if existing is not None:
                out[name] = existing.id
                continue
            out[name] = self._register(lambda cid, named=found, name=name: L.Collection(
                id=cid, kind="suite", name=name, path=None, names=[n for n, _ in named], levels=[lv for _, lv in named],
                info=[{} for _ in named], measures=self.measures)).id
        return out

    def policies(self) -> list[dict[str, Any]]:
        """Every run with a checkpoint: what the level page offers to play a level with."""
        out = []
        for run in self.runs.values():
            checkpoints = run.checkpoints()
            if checkpoints:
                seeds = run.record.get("seeds") or []
                out.append({"run": run.id, "name": run.name, "method": run.method, "checkpoints": checkpoints,
                            "seeds": seeds, "lanes": len(seeds) if run.kind == "train" else None})
        return out

    # ------------------------------------------------------------------------ the API
    def handle(self, url: str) -> tuple[int, str, bytes, dict[str, str]]:
        """(status, content type, body, extra headers) of GET `url`."""
        parts = urlsplit(url)
        query = {k: v[-1] for k, v in parse_qs(parts.query).items()}
        segments = [s for s in parts.path.split("/") if s]
        try:
            result = self._route(segments[1:] if segments[:1] == ["api"] else None, query)
        except NotFound as exc:
            return _json(404, {"error": str(exc)})
        except UserError as exc:
            return _json(400, {"error": str(exc).splitlines()[0]})
        if isinstance(result, tuple):
            return result
        return _json(200, result)

    def _route(self, s: list[str] | None, q: dict[str, str]):
        if s is None:
            raise NotFound("not an API path")
        if s == ["items"]:
            return self.items()
        if len(s) >= 2 and s[0] == "collection":
            c = self.collection(s[1])
            if len(s) == 2:
                return {**c.summary(), "rows": c.rows()}
            if s[2:] == ["log"]:
                return self.log(c)
            if len(s) >= 4 and s[2] == "level":
                index = _int(s[3], "level")
                c.level(index)
                if len(s) == 4:
                    return self.level(c, index)
                if s[4:] == ["picture.png"]:
                    return self.picture(c, index, _int(q.get("size", str(THUMBNAIL_SIZE)), "size"))
        if s[:1] == ["replay"]:
            if len(s) == 1:
                return self.replay(q)
            if len(s) == 4 and s[2] == "frame" and s[3].endswith(".png"):
                return 200, "image/png", self.replays.frame_png(s[1], _int(s[3][:-4], "frame")), {}
            if len(s) == 3 and s[2] == "replay.gif":
                return 200, "image/gif", self.replays.gif_bytes(s[1]), {
                    "Content-Disposition": f'attachment; filename="replay-{s[1]}.gif"'}
        if len(s) >= 2 and s[0] == "run":
            run = self.run(s[1])
            if len(s) == 2:
                return self.run_page(run)
            if s[2:] == ["metric"]:
                return run.metric_series(q.get("name", ""))
            if s[2:] == ["evaluations"]:
                return run.evaluations()
            if s[2:] == ["buffer"]:
                return self.buffer(run)
        if len(s) == 2 and s[0] == "sweep":
            sweep = self.sweeps.get(s[1])
            if sweep is None:
                raise NotFound(f"no sweep {s[1]!r}")
            return {**sweep, "runs": [self.runs[rid].summary() for rid in sweep["runs"]]}
        raise NotFound(f"no API path /api/{'/'.join(s)}")

    def log(self, c: L.Collection) -> dict[str, Any]:
        rows = c.log_rows()
        by_status: dict[str, int] = {}
        by_reason: dict[str, int] = {}
        for row in rows:
            by_status[str(row["status"])] = by_status.get(str(row["status"]), 0) + 1
            if row["status"] != "accepted":
                by_reason[str(row["reason"])] = by_reason.get(str(row["reason"]), 0) + 1
        return {"id": c.id, "name": c.name, "log": None if c.log_path is None else str(c.log_path),
                "attempts": len(rows), "by_status": by_status, "by_reason": by_reason, "rows": rows}

    def level(self, c: L.Collection, index: int) -> dict[str, Any]:
        row = c.row(index)
        plans = []
        if row.get("plan"):
            plans.append({"label": "solving plan found by `vsfl headroom`", "plan": row["plan"]})
        if row.get("suite_plan") and row.get("suite_plan") != row.get("plan"):
            plans.append({"label": "the suite's solving plan", "plan": row["suite_plan"]})
        plans.append({"label": "no clicks", "plan": []})
        from vsfl.game.level import fast_backend_refusal

        level = c.levels[index]
        refusal = fast_backend_refusal(level)
        return {"collection": {"id": c.id, "name": c.name, "kind": c.kind, "levels": c.size}, "row": row,
                "level": level.to_dict(), "eliminable_blocks": list(level.eliminable_blocks), "plans": plans,
                "policies": self.policies(), "batched_backend": refusal is None, "batched_refusal": refusal,
                "online": self._online_provenance(c, index)}

    def _online_provenance(self, c: L.Collection, index: int) -> dict[str, Any] | None:
        """For a level added online (a collection of kind "online"): {run, run_name, pool_index,
        added_after_iteration, examples_iteration, examples: [{hash, success, collection?,
        index?, name?}]}, each example (a level the prompt showed) located in the run's pool or
        among its levels added online where it is there; None for any other level."""
        if c.kind != "online":
            return None
        info = c.info[index]
        run = self.runs.get(str(c.meta.get("run")))
        places: dict[str, tuple[str, int]] = {}
        if run is not None:
            derived = self.run_collections(run)
            for cid in (derived["pool"], derived["online"]):
                if cid is not None:
                    for i, digest in enumerate(self.collections[cid].hashes):
                        places.setdefault(digest, (cid, i))
        hashes, success = info.get("example_hashes") or [], info.get("example_success") or []
        examples = []
        for k, digest in enumerate(hashes):
            example: dict[str, Any] = {"hash": digest, "success": success[k] if k < len(success) else None}
            if digest in places:
                cid, i = places[digest]
                example.update(collection=cid, index=i, name=self.collections[cid].names[i])
            examples.append(example)
        return {"run": c.meta.get("run"), "run_name": c.meta.get("run_name"),
                **{k: info.get(k) for k in L.ONLINE_FIELDS}, "examples": examples}

    def picture(self, c: L.Collection, index: int, size: int):
        from vsfl.game.render import render_level

        if not 16 <= size <= MAX_PICTURE:
            raise UserError(f"size must be 16..{MAX_PICTURE} pixels, got {size}")
        key = (index, size)
        if key not in c.pictures:  # drawn at its size (a 600 px picture reduced is smoother, ~6x slower)
            c.pictures[key] = png_bytes(render_level(c.levels[index], size=size))
        return 200, "image/png", c.pictures[key], {"Cache-Control": "max-age=3600"}

    def replay(self, q: dict[str, str]) -> dict[str, Any]:
        c = self.collection(q.get("collection", ""))
        level = c.level(_int(q.get("level", ""), "level"))
        if "plan" in q:
            try:
                plan = json.loads(q["plan"])
            except json.JSONDecodeError as exc:
                raise UserError(f"plan: not JSON ({exc.msg}); write it as [[time_s, block_index], ...]") from None
            return self.replays.plan(level, plan)
        if "run" in q:
            from vsfl.ppo import checkpoint

            run = self.run(q["run"])
            iterations = run.checkpoints()
            if not iterations:
                raise UserError(f"{run.name}: the run has no checkpoint to play")
            wanted = _int(q.get("checkpoint", str(iterations[-1])), "checkpoint")
            if wanted not in iterations:
                raise UserError(f"{run.name}: no checkpoint {wanted} (it has {', '.join(map(str, iterations))})")
            folder = checkpoint.checkpoint_root(run.path) / str(wanted)
            return self.replays.policy(level, folder, lane=_int(q.get("lane", "0"), "lane"),
                                       greedy=q.get("greedy", "0") in ("1", "true"), seed=_int(q.get("seed", "0"), "seed"),
                                       label={"run": run.id, "run_name": run.name, "method": run.method})
        raise UserError("replay: give plan=[[time_s, block], ...] or run=RUN (with checkpoint, lane, greedy, seed)")

    def _levels_by_hash(self, pool: L.Collection | None, buffer_id: str | None) -> dict[str, tuple[str, int]]:
        """level hash -> (collection id, index): the run's pool levels first, as written and as a
        buffer holds them (float32 coordinates, `to_level(from_level(.))`), then its buffer levels."""
        from vsfl.game.level_arrays import UnsupportedLevel, from_level, to_level

        by_hash: dict[str, tuple[str, int]] = {}
        if pool is not None:
            if pool.id not in self._float32_hashes:
                rounded = []
                for level in pool.levels:
                    try:
                        rounded.append(to_level(from_level(level)).stable_hash())
                    except UnsupportedLevel:
                        rounded.append(None)
                self._float32_hashes[pool.id] = rounded
            for i, (digest, rounded) in enumerate(zip(pool.hashes, self._float32_hashes[pool.id])):
                by_hash.setdefault(digest, (pool.id, i))
                if rounded is not None:
                    by_hash.setdefault(rounded, (pool.id, i))
        if buffer_id is not None:
            for i, digest in enumerate(self.collections[buffer_id].hashes):
                by_hash.setdefault(digest, (buffer_id, i))
        return by_hash

    def run_page(self, run: RunFolder) -> dict[str, Any]:
        from vsfl.experiments import headroom

        derived = self.run_collections(run)
        hashes = (run.record.get("eval") or {}).get("hashes") or {}
        baselines = {}
        for name, digest in hashes.items():
            found = headroom.for_hash(digest, name)
            baselines[name] = None if found is None else {"random_policy": found.random_mean,
                                                          "solvable": found.solvable_share}
        return {**run.summary(), "record": run.record, "metrics": run.metric_names(), "collections": derived,
                "headroom": baselines}

    def buffer(self, run: RunFolder) -> dict[str, Any]:
        """`RunFolder.buffer` with each entry's level located: {"collection", "index"} (a pool
        index past the initial pool: the level added online at that index)."""
        derived = self.run_collections(run)
        data = run.buffer()
        pool = self.collections.get(derived["pool"]) if derived["pool"] else None
        online = self.collections.get(derived["online"]) if derived["online"] else None
        online_at = {} if online is None else {info["pool_index"]: i for i, info in enumerate(online.info)}
        named_by_hash = any("hash" in e for snapshot in data["snapshots"] for e in snapshot["entries"])
        by_hash = self._levels_by_hash(pool, derived["buffer"]) if named_by_hash else {}
        for snapshot in data["snapshots"]:
            for entry in snapshot["entries"]:
                if "pool_index" in entry and pool is not None and 0 <= entry["pool_index"] < pool.size:
                    entry["collection"], entry["index"] = pool.id, entry["pool_index"]
                elif "pool_index" in entry and entry["pool_index"] in online_at:
                    entry["collection"], entry["index"] = online.id, online_at[entry["pool_index"]]
                elif "hash" in entry and entry["hash"] in by_hash:
                    entry["collection"], entry["index"] = by_hash[entry["hash"]]
        return {"method": run.method, **data, "collections": derived}


def _suite_levels(name: str) -> list | None:
    """The (name, level) pairs of suite `name` as a run's test set holds them, read without
    building JAX arrays: those the JAX backend runs (`testsets.level_set` leaves the others out),
    or every level of a suite that plays the others on pymunk (``pymunk_fallback``: iphyre, an
    evaluation set keeps them); None when `name` is no present suite."""
    from vsfl.game.level import fast_backend_refusal
    from vsfl.generators.suites import load_suite, pymunk_fallback, read_suite, suite_path

    if "/" in name or not suite_path(name).is_file():
        return None
    try:
        keep_all = pymunk_fallback(read_suite(name))
        return [(n, lv) for n, lv in load_suite(name) if keep_all or fast_backend_refusal(lv) is None]
    except UserError:
        return None


def _int(text: str, what: str) -> int:
    try:
        return int(text)
    except (TypeError, ValueError):
        raise UserError(f"{what}: expected an integer, got {text!r}") from None


def _json(status: int, value: Any) -> tuple[int, str, bytes, dict[str, str]]:
    body = json.dumps(clean_json(value), allow_nan=False, separators=(",", ":")).encode()
    return status, "application/json", body, {"Cache-Control": "no-store"}
