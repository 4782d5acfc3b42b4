"""Checkpoints (orbax): everything a resumed run needs, and a policy rebuildable from the file
alone (Brax's habit).

A checkpoint directory `<run>/checkpoints/<iteration>/` holds three items:

- `state`:  the whole `TrainState` (params, optimiser state, step counters, curriculum pytree,
            PRNG key), with a leading seed axis when seeds were vmapped;
- `policy`: the parameters {"actor", "critic"} again, small, restorable without knowing the
            curriculum's pytree;
- `config`: JSON {"ppo": PPOConfig fields, "run": whatever the caller records (method, seeds,
            level source, ...)}.

`load_policy(path)` rebuilds the networks from `config` and restores `policy`; `restore_state`
needs an abstract `TrainState` (from `jax.eval_shape` of the same trainer's init) to restore the
exact pytree types.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import jax

from vsfl.errors import UserError
from vsfl.ppo.config import PPOConfig
from vsfl.ppo.networks import Networks, make_networks

ITEMS = ("state", "policy", "config")
CHECKPOINT_DIR = "checkpoints"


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


def save_checkpoint(run_dir: str | Path, iteration: int, state: Any, config: PPOConfig,
                    run_info: dict | None = None, max_to_keep: int | None = 2) -> Path:
    """Write checkpoint `iteration` of a run (blocking until it is on disk). Returns its folder."""
    ocp = _orbax()
    root = checkpoint_root(run_dir)
    manager = _manager(root, max_to_keep=max_to_keep)
    meta = {"ppo": config.to_dict(), "run": dict(run_info or {})}
    manager.save(int(iteration), args=ocp.args.Composite(
        state=ocp.args.StandardSave(state), policy=ocp.args.StandardSave(state.runner.params),
        config=ocp.args.JsonSave(meta)), force=True)
    manager.wait_until_finished()
    manager.close()
    return root / str(int(iteration))


def _locate(path: str | Path) -> tuple[Path, int]:
    """(checkpoints root, iteration) of a run folder (its latest checkpoint), a checkpoints
    folder (its latest) or one checkpoint folder."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"no checkpoint at {path}: the path does not exist")
    candidates = [(path / CHECKPOINT_DIR, None), (path, None)]
    if path.name.isdigit():
        candidates.insert(0, (path.parent, int(path.name)))
    for root, step in candidates:
        if not root.is_dir():
            continue
        steps = sorted(int(p.name) for p in root.iterdir() if p.is_dir() and p.name.isdigit()
                       and (p / "config").exists())
        if step is not None and step in steps:
            return root, step
        if step is None and steps:
            return root, steps[-1]
    raise UserError(f"no checkpoint found in {path} (expected {CHECKPOINT_DIR}/<iteration>/ with state, policy, "
                    "config)")


def latest_iteration(run_dir: str | Path) -> int | None:
    """The iteration of the run's latest complete checkpoint, or None when it has none."""
    try:
        return _locate(run_dir)[1]
    except UserError:
        return None


def load_config(path: str | Path) -> tuple[PPOConfig, dict]:
    """(PPOConfig, run info) stored in a checkpoint (run folder, checkpoints folder or one
    checkpoint)."""
    ocp = _orbax()
    root, step = _locate(path)
    manager = _manager(root, create=False)
    try:
        meta = manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore())).config
    finally:
        manager.close()
    if not isinstance(meta, dict) or "ppo" not in meta:
        raise UserError(f"checkpoint {root / str(step)} has no PPO config")
    return PPOConfig.from_dict(meta["ppo"]), meta.get("run", {})


def load_policy(path: str | Path) -> tuple[PPOConfig, Networks, dict, dict]:
    """Rebuild a policy from a checkpoint alone: (config, networks, params, run info). params has
    a leading seed axis when the run vmapped seeds (run info "num_seeds")."""
    ocp = _orbax()
    config, run_info = load_config(path)
    root, step = _locate(path)
    manager = _manager(root, create=False)
    try:
        params = manager.restore(step, args=ocp.args.Composite(policy=ocp.args.StandardRestore())).policy
    finally:
        manager.close()
    return config, make_networks(config), params, run_info


def restore_state(path: str | Path, abstract_state: Any) -> tuple[Any, int]:
    """The `TrainState` of a checkpoint and its iteration. `abstract_state`: a pytree of
    `jax.ShapeDtypeStruct` with the structure that was saved (`jax.eval_shape` of the init)."""
    ocp = _orbax()
    root, step = _locate(path)
    manager = _manager(root, create=False)
    try:
        restored = manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state)))
    except (ValueError, KeyError, TypeError) as exc:
        raise UserError(f"checkpoint {root / str(step)} does not match this run's state: "
                        f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
    finally:
        manager.close()
    return restored.state, step


def abstract_of(tree: Any) -> Any:
    """Shapes and dtypes of a concrete pytree, for `restore_state`."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)
