"""Checkpoints (orbax): everything a resumed run needs, and a policy rebuildable from the file
alone (Brax's habit), each with a checksum manifest.

A checkpoint directory `<run>/checkpoints/<iteration>/` holds three items:

- `state`:  the whole `TrainState` (params, optimiser state, step counters, curriculum pytree,
            PRNG key), with a leading seed axis when seeds were vmapped;
- `policy`: the parameters {"actor", "critic"} again, small, restorable without knowing the
            curriculum's pytree;
- `config`: JSON {"ppo": PPOConfig fields, "run": whatever the caller records (method, seeds,
            level source, ...), "integrity": "sha256-manifest"};

and, written last and atomically (a temporary file renamed over), `vsfl_manifest.json`: the size
and SHA-256 of every other file of the checkpoint. A checkpoint whose config says
"integrity" but that has no manifest is incomplete (the save was cut between orbax's commit and
the manifest); one whose config does not say it was written before manifests existed (a *legacy*
checkpoint) and is loaded with the checks that remain possible: it must restore, and its weights
must be finite.

Loading (`load_config`, `load_policy`, `restore_state`) verifies the whole checkpoint first and
checks that every loaded weight (parameters, optimiser state) is finite; a damaged checkpoint is
a `DamagedCheckpoint` (a `UserError`, one line naming the file and what is wrong with it).
`resume_from` restores the newest intact checkpoint of a run folder, moving damaged newer ones
aside to `<run>/checkpoints-damaged/` (nothing is deleted) and saying so in one line each.

`locate(path)` is the lookup every caller uses: a run folder (its latest checkpoint), a
checkpoints folder (its latest) or one checkpoint folder -> (checkpoints root, iteration).
`load_policy(path)` rebuilds the networks from `config` and restores `policy`; `restore_state`
needs an abstract `TrainState` (from `jax.eval_shape` of the same trainer's init) to restore the
exact pytree types.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from vsfl.errors import UserError
from vsfl.ppo.config import PPOConfig
from vsfl.ppo.networks import Networks, make_networks

ITEMS = ("state", "policy", "config")
CHECKPOINT_DIR = "checkpoints"
DAMAGED_DIR = "checkpoints-damaged"
"""Where `resume_from` moves the damaged checkpoints it skips (beside `checkpoints/`)."""
MANIFEST = "vsfl_manifest.json"
MANIFEST_FORMAT = "vsfl-checkpoint-manifest/1"
INTEGRITY = "sha256-manifest"
"""The config's "integrity" value in checkpoints that come with a manifest."""
CONFIG_FILE = "config/metadata"
"""The JSON file orbax's JsonSave writes for the `config` item."""


class DamagedCheckpoint(UserError):
    """A checkpoint that fails its checks: `file` (relative to the checkpoint folder, or an item
    name) and `reason` say what is wrong; str() is one line."""

    def __init__(self, folder: Path, file: str, reason: str):
        self.folder, self.file, self.reason = Path(folder), file, reason
        super().__init__(f"checkpoint {self.folder} is damaged ({file}: {reason})")

    @property
    def step(self) -> int | None:
        return int(self.folder.name) if self.folder.name.isdigit() else None


def _orbax():
    import orbax.checkpoint as ocp

    # orbax logs every save at INFO/WARNING through absl; keep a run's console to the progress bar.
    logging.getLogger("absl").setLevel(logging.ERROR)
    return ocp


def _manager(directory: Path, max_to_keep: int | None = 2, create: bool = True):
    ocp = _orbax()
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=create)
    return ocp.CheckpointManager(directory.resolve(), options=options, item_names=ITEMS)


def checkpoint_root(run_dir: str | Path) -> Path:
    return Path(run_dir) / CHECKPOINT_DIR


# ------------------------------------------------------------------------------------ integrity
def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    if not text:
        return type(exc).__name__
    text = text.splitlines()[0].split(" See full TensorStore details")[0].rstrip(". ")
    return f"{type(exc).__name__}: {text[:200]}"


def _sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _checkpoint_files(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file() and p.name != MANIFEST
                  and not p.name.startswith(f".{MANIFEST}"))


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_manifest(folder: str | Path) -> Path:
    """Write `folder/vsfl_manifest.json` (size and SHA-256 of every other file) atomically: a
    temporary file, flushed to disk, renamed over. Returns its path."""
    folder = Path(folder)
    files = {}
    for name in _checkpoint_files(folder):
        path = folder / name
        files[name] = {"bytes": path.stat().st_size, "sha256": _sha256(path)}
    data = {"format": MANIFEST_FORMAT, "algorithm": "sha256", "step": int(folder.name) if folder.name.isdigit()
            else None, "files": files}
    temporary = folder / f".{MANIFEST}.tmp"
    with open(temporary, "w") as f:
        f.write(json.dumps(data, indent=1) + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(temporary, folder / MANIFEST)
    _fsync_dir(folder)
    return folder / MANIFEST


def _read_config_file(folder: Path) -> dict:
    path = folder / CONFIG_FILE
    if not (folder / "config").is_dir():
        raise DamagedCheckpoint(folder, "config/", "folder missing")
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise DamagedCheckpoint(folder, CONFIG_FILE, "missing") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DamagedCheckpoint(folder, CONFIG_FILE, f"not readable JSON ({_first_line(exc)})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("ppo"), dict):
        raise DamagedCheckpoint(folder, CONFIG_FILE, "holds no PPO config")
    return meta


def verify(folder: str | Path) -> str:
    """Check one checkpoint folder against its manifest. Returns "verified", or "legacy" for a
    checkpoint written before manifests (no manifest and a config without "integrity"; only its
    loading and the finite check can tell it is damaged). Raises `DamagedCheckpoint` naming the
    first damaged file: missing, of another size, of another SHA-256, an unreadable manifest, or
    no manifest in a checkpoint that should have one (an interrupted save)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DamagedCheckpoint(folder, ".", "folder missing")
    manifest = folder / MANIFEST
    if not manifest.exists():
        meta = _read_config_file(folder)
        if meta.get("integrity") == INTEGRITY:
            raise DamagedCheckpoint(folder, MANIFEST, "missing: the save did not finish")
        return "legacy"
    try:
        data = json.loads(manifest.read_text())
        files = data["files"]
        if data.get("format") != MANIFEST_FORMAT or not isinstance(files, dict):
            raise ValueError(f"not a {MANIFEST_FORMAT} manifest")
        expected = {str(name): (int(entry["bytes"]), str(entry["sha256"])) for name, entry in files.items()}
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError) as exc:
        raise DamagedCheckpoint(folder, MANIFEST, f"unreadable ({_first_line(exc)})") from None
    for item in ITEMS:
        if any(name.startswith(f"{item}/") for name in expected) and not (folder / item).is_dir():
            raise DamagedCheckpoint(folder, f"{item}/", "folder missing")
    for name, (size, digest) in sorted(expected.items()):
        path = folder / name
        if not path.is_file():
            raise DamagedCheckpoint(folder, name, "missing")
        actual = path.stat().st_size
        if actual < size:
            raise DamagedCheckpoint(folder, name, f"truncated: {actual} of {size} bytes")
        if actual != size:
            raise DamagedCheckpoint(folder, name, f"{actual} bytes, {size} expected")
        if _sha256(path) != digest:
            raise DamagedCheckpoint(folder, name, "checksum mismatch (SHA-256)")
    return "verified"


def check_finite(tree: Any, folder: str | Path, item: str) -> None:
    """Raise `DamagedCheckpoint` when a floating-point leaf of `tree` holds NaN or infinity."""
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    for path, leaf in leaves:
        value = np.asarray(leaf)
        if np.issubdtype(value.dtype, np.inexact) and not np.isfinite(value).all():
            name = "/".join(str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k)))) for k in path)
            bad = int(value.size - np.isfinite(value).sum())
            raise DamagedCheckpoint(Path(folder), item, f"{bad} non-finite value(s) in {name or 'the weights'}")


def non_finite_leaf(tree: Any) -> str | None:
    """The path of the first floating-point leaf of `tree` that holds NaN or infinity, or None."""
    try:
        check_finite(tree, Path("."), "")
    except DamagedCheckpoint as exc:
        return exc.reason.split(" in ", 1)[-1]
    return None


# ------------------------------------------------------------------------------------ lookup
def _step_folders(root: Path) -> list[int]:
    """Iterations of the checkpoint folders in `root` (every folder named by a number: orbax
    writes into a temporary name and renames, so a numbered folder is a committed save)."""
    if not root.is_dir():
        return []
    return sorted(int(p.name) for p in root.iterdir() if p.is_dir() and p.name.isdigit())


def locate(path: str | Path) -> tuple[Path, int]:
    """(checkpoints root, iteration) of a run folder (its latest checkpoint), a checkpoints
    folder (its latest) or one checkpoint folder. Does not check the checkpoint (`verify`).
    Raises `UserError` when there is none."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"no checkpoint at {path}: the path does not exist")
    if not path.is_dir():
        raise UserError(f"no checkpoint at {path}: it is a file, not a run or checkpoint folder")
    candidates = [(path / CHECKPOINT_DIR, None), (path, None)]
    if path.name.isdigit():
        candidates.insert(0, (path.parent, int(path.name)))
    for root, step in candidates:
        steps = _step_folders(root)
        if step is not None and step in steps:
            return root, step
        if step is None and steps:
            return root, steps[-1]
    raise UserError(f"no checkpoint found in {path} (expected {CHECKPOINT_DIR}/<iteration>/ with state, policy, "
                    "config)")


def checkpoint_folder(path: str | Path) -> Path:
    """The one checkpoint folder `locate(path)` names."""
    root, step = locate(path)
    return root / str(step)


def iterations(run_dir: str | Path) -> list[int]:
    """Iterations of every checkpoint folder of a run (oldest first; not checked)."""
    return _step_folders(checkpoint_root(run_dir))


def latest_iteration(run_dir: str | Path) -> int | None:
    """The iteration of the run's latest checkpoint folder, or None when it has none (the
    folder is not checked: see `verify`)."""
    try:
        return locate(run_dir)[1]
    except UserError:
        return None


def _with_intact_hint(exc: DamagedCheckpoint) -> DamagedCheckpoint:
    """`exc` with the newest older intact checkpoint of the same root named, when there is one."""
    root = exc.folder.parent
    if exc.step is None:
        return exc
    for step in reversed([s for s in _step_folders(root) if s < exc.step]):
        try:
            verify(root / str(step))
        except UserError:
            continue
        hinted = DamagedCheckpoint(exc.folder, exc.file, exc.reason)
        hinted.args = (f"{exc}; the older checkpoint {root / str(step)} is intact",)
        return hinted
    return exc


def _checked(path: str | Path) -> tuple[Path, str]:
    """The checkpoint folder of `path` and its `verify` status; a damaged one raises, naming an
    older intact checkpoint of the run when there is one."""
    folder = checkpoint_folder(path)
    try:
        return folder, verify(folder)
    except DamagedCheckpoint as exc:
        raise _with_intact_hint(exc) from None


# ------------------------------------------------------------------------------------ save
def save_checkpoint(run_dir: str | Path, iteration: int, state: Any, config: PPOConfig,
                    run_info: dict | None = None, max_to_keep: int | None = 2) -> Path:
    """Write checkpoint `iteration` of a run (blocking until it is on disk), then its manifest.
    Returns its folder. Refuses (`UserError`) parameters or optimiser state with NaN or inf."""
    bad = non_finite_leaf({"params": state.runner.params, "opt_state": state.runner.opt_state})
    if bad is not None:
        raise UserError(f"not saving checkpoint {iteration} of {run_dir}: non-finite values in {bad}")
    ocp = _orbax()
    root = checkpoint_root(run_dir)
    manager = _manager(root, max_to_keep=max_to_keep)
    meta = {"ppo": config.to_dict(), "run": dict(run_info or {}), "integrity": INTEGRITY}
    manager.save(int(iteration), args=ocp.args.Composite(
        state=ocp.args.StandardSave(state), policy=ocp.args.StandardSave(state.runner.params),
        config=ocp.args.JsonSave(meta)), force=True)
    manager.wait_until_finished()
    manager.close()
    folder = root / str(int(iteration))
    write_manifest(folder)
    return folder


# ------------------------------------------------------------------------------------ load
def _config_of(folder: Path) -> tuple[PPOConfig, dict]:
    meta = _read_config_file(folder)
    try:
        config = PPOConfig.from_dict(meta["ppo"])
    except (TypeError, ValueError, KeyError) as exc:
        raise DamagedCheckpoint(folder, CONFIG_FILE, f"not a PPO config ({_first_line(exc)})") from None
    run = meta.get("run", {})
    return config, run if isinstance(run, dict) else {}


def load_config(path: str | Path) -> tuple[PPOConfig, dict]:
    """(PPOConfig, run info) stored in a checkpoint (run folder, checkpoints folder or one
    checkpoint), after checking the checkpoint."""
    folder, _ = _checked(path)
    return _config_of(folder)


def _restore_item(folder: Path, item: str, abstract: Any = None, status: str = "verified") -> Any:
    ocp = _orbax()
    if not (folder / item).is_dir():
        raise DamagedCheckpoint(folder, f"{item}/", "folder missing")
    try:
        checkpointer = ocp.StandardCheckpointer()
        try:
            return checkpointer.restore((folder / item).resolve(), abstract)
        finally:
            checkpointer.close()
    except (ValueError, KeyError, TypeError) as exc:
        if status == "legacy":
            raise DamagedCheckpoint(folder, item, f"cannot be restored ({_first_line(exc)})") from None
        raise UserError(f"checkpoint {folder} does not match this run's {item}: {_first_line(exc)}") from None
    except Exception as exc:  # tensorstore and orbax raise many types for unreadable data
        # chained, not `from None`: with no narrower type to name, the original error is kept for debugging
        raise DamagedCheckpoint(folder, item, f"cannot be restored ({_first_line(exc)})") from exc


def load_policy(path: str | Path) -> tuple[PPOConfig, Networks, dict, dict]:
    """Rebuild a policy from a checkpoint alone: (config, networks, params, run info). params has
    a leading seed axis when the run vmapped seeds (run info "num_seeds"). Raises
    `DamagedCheckpoint` when the checkpoint fails its checks or a weight is not finite."""
    folder, status = _checked(path)
    config, run_info = _config_of(folder)
    params = _restore_item(folder, "policy", status=status)
    check_finite(params, folder, "policy")
    return config, make_networks(config), params, run_info


def _restore_state_at(folder: Path, abstract_state: Any, status: str) -> Any:
    state = _restore_item(folder, "state", abstract_state, status)
    runner = getattr(state, "runner", None)
    if runner is not None:
        check_finite({"params": runner.params, "opt_state": runner.opt_state}, folder, "state")
    return state


def restore_state(path: str | Path, abstract_state: Any) -> tuple[Any, int]:
    """The `TrainState` of a checkpoint and its iteration. `abstract_state`: a pytree of
    `jax.ShapeDtypeStruct` with the structure that was saved (`jax.eval_shape` of the init)."""
    folder, status = _checked(path)
    return _restore_state_at(folder, abstract_state, status), int(folder.name)


def save_finished(folder: str | Path) -> bool:
    """Whether the save of checkpoint `folder` got to its end: it has a manifest, or it is a
    legacy checkpoint (its config predates manifests). False for a save cut between orbax's
    commit and the manifest (a kill mid-checkpoint) and for a folder without a readable config.
    Does not check the files (`verify` does)."""
    folder = Path(folder)
    if (folder / MANIFEST).exists():
        return True
    try:
        return _read_config_file(folder).get("integrity") != INTEGRITY
    except DamagedCheckpoint:
        return False


def set_aside(run_dir: str | Path, step: int) -> Path:
    """Move checkpoint `step` of `run_dir` to `<run>/checkpoints-damaged/<step>` (a new name if
    that is taken; nothing is deleted). Returns where it went."""
    run_dir = Path(run_dir)
    aside = _unique(run_dir / DAMAGED_DIR / str(step))
    aside.parent.mkdir(parents=True, exist_ok=True)
    shutil.move(str(checkpoint_root(run_dir) / str(step)), str(aside))
    return aside


def _unique(path: Path) -> Path:
    candidate, n = path, 1
    while candidate.exists():
        n += 1
        candidate = path.with_name(f"{path.name}-{n}")
    return candidate


def _say(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def resume_from(run_dir: str | Path, abstract_state: Any,
                check: Callable[[PPOConfig, dict], None] | None = None,
                note: Callable[[str], None] | None = None) -> tuple[Any, int, PPOConfig, dict]:
    """(state, iteration, config, run info) of the newest intact checkpoint of `run_dir`.

    From the newest checkpoint down: verify it, read its config and hand it to `check` (which
    raises `UserError` when the run cannot be resumed with it: that error stops the search),
    restore the state and check its weights are finite. A damaged checkpoint is passed over with
    one line to `note` (default: stderr), "checkpoint step N is damaged (FILE: reason); resuming
    from step M", and moved to `<run>/checkpoints-damaged/N` so that the resumed run can write
    step N again. Raises `UserError` when there is no checkpoint or none is intact (then nothing
    is moved)."""
    run_dir = Path(run_dir)
    root = checkpoint_root(run_dir)
    steps = _step_folders(root)
    if not steps:
        raise UserError(f"nothing to resume in {run_dir}: it holds no checkpoint")
    damaged: list[DamagedCheckpoint] = []
    for step in reversed(steps):
        folder = root / str(step)
        try:
            status = verify(folder)
            config, run_info = _config_of(folder)
            if check is not None:
                check(config, run_info)
            state = _restore_state_at(folder, abstract_state, status)
        except DamagedCheckpoint as exc:
            damaged.append(exc)
            continue
        for exc in damaged:
            aside = set_aside(run_dir, int(exc.folder.name))
            (note or _say)(f"checkpoint step {exc.step} is damaged ({exc.file}: {exc.reason}); resuming from step "
                           f"{step} (the damaged one is kept in {aside})")
        return state, step, config, run_info
    details = "; ".join(f"step {exc.step}: {exc.file}: {exc.reason}" for exc in damaged)
    raise UserError(f"cannot resume {run_dir}: no intact checkpoint ({details})")


def abstract_of(tree: Any) -> Any:
    """Shapes and dtypes of a concrete pytree, for `restore_state`."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)
