"""The host loop of a training run: jitted chunks (vmapped over seeds), and between them the
metrics log, checkpoints and progress bar. Nothing here runs under jit.

    trainer = make_trainer(config, curriculum)
    state = run_training(trainer, "runs/x", seeds=[0, 1, 2])                # fresh
    state = run_training(trainer, "runs/x", seeds=[0, 1, 2], resume=True)   # after a kill

Files of a run folder: `metrics.jsonl` (one line per iteration and seed: "iteration", "seed"
and the namespaced metrics; non-finite values are written as null) and `checkpoints/<iteration>/`
(`vsfl.ppo.checkpoint`). A resumed run restarts from the latest checkpoint, drops the metric lines
written after it, and reproduces the uninterrupted run exactly (same jitted chunks, same keys).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vsfl.errors import UserError
from vsfl.ppo import checkpoint
from vsfl.ppo.config import PPOConfig
from vsfl.ppo.train import Trainer, TrainState

METRICS_FILE = "metrics.jsonl"

_CHUNK_FUNCTIONS: dict[tuple[int, int], tuple[Any, Any]] = {}
"""(id of a trainer's run_chunk, chunk length) -> (run_chunk, jitted vmapped chunk), so that
calls of `run_training` with the same trainer (a resume in the same process) compile once."""


def seeds_chunk_function(trainer: Trainer, length: int):
    """`jit(vmap(run_chunk))` of `length` iterations for `trainer`, compiled once per process."""
    key = (id(trainer.run_chunk), length)
    cached = _CHUNK_FUNCTIONS.get(key)
    if cached is None or cached[0] is not trainer.run_chunk:
        cached = (trainer.run_chunk, jax.jit(jax.vmap(lambda s: trainer.run_chunk(s, length))))
        _CHUNK_FUNCTIONS[key] = cached
    return cached[1]


def _json_value(x: Any):
    x = float(x)
    return x if math.isfinite(x) else None


def metric_lines(metrics: dict[str, np.ndarray], seeds: Sequence[int]) -> list[dict]:
    """Host metrics of a chunk ([S, n] per key) as one dict per iteration and seed."""
    iterations = np.asarray(metrics["charts/train_iterations"])
    lines = []
    for i in range(iterations.shape[1]):
        for s, seed in enumerate(seeds):
            line = {"iteration": int(iterations[s, i]), "seed": int(seed)}
            line.update({k: _json_value(v[s, i]) for k, v in sorted(metrics.items()) if k != "charts/train_iterations"})
            lines.append(line)
    return lines


def _truncate_metrics(path: Path, last_iteration: int) -> None:
    """Keep the metric lines of iterations up to `last_iteration` (those the checkpoint covers)."""
    if not path.exists():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line)["iteration"] <= last_iteration:
                kept.append(line)
        except (json.JSONDecodeError, KeyError, TypeError):
            continue  # a line cut by the kill
    path.write_text("".join(k + "\n" for k in kept))


def training_progress(enabled: bool, label: str = "train"):
    """The rich progress bar of a training run: training steps done of the total, steps/s (the
    task's `rate` field), elapsed time and ETA. `enabled=False` draws nothing."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(), TextColumn("train steps"),
                    TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), TextColumn("ETA"),
                    TimeRemainingColumn(), disable=not enabled, transient=False)


def run_training(trainer: Trainer, run_dir: str | Path, seeds: Sequence[int] = (0,), *, resume: bool = False,
                 run_info: dict | None = None, checkpoint_every: int = 1, stop_after_chunks: int | None = None,
                 progress: bool = True, on_chunk: Callable[[TrainState, dict, int], None] | None = None
                 ) -> TrainState:
    """Run (or resume) a training run in `run_dir`; returns the final `TrainState` (leading seed
    axis). `checkpoint_every`: chunks between checkpoints (the last chunk is always saved);
    `stop_after_chunks`: stop after that many chunks of this call (to split a run). `on_chunk(state,
    host_metrics, iteration)` runs after each chunk (evaluation hooks)."""
    config: PPOConfig = trainer.config
    run_dir = Path(run_dir)
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise UserError("give at least one seed")
    run_info = {**(run_info or {}), "seeds": seeds, "num_seeds": len(seeds)}
    keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
    init = jax.jit(jax.vmap(trainer.init))
    done_iterations = 0
    existing = checkpoint.latest_iteration(run_dir)
    if resume and existing is not None:
        def same_run(stored: PPOConfig, stored_info: dict) -> None:
            if stored != config:
                changed = sorted(k for k, v in config.to_dict().items() if stored.to_dict().get(k) != v)
                raise UserError(f"cannot resume {run_dir}: its config differs in {', '.join(changed)}")
            if stored_info.get("seeds") != seeds:
                raise UserError(f"cannot resume {run_dir}: it was run with seeds {stored_info.get('seeds')}, "
                                f"not {seeds}")

        # the newest intact checkpoint (a damaged newer one is moved aside, with a line on stderr)
        state, done_iterations, _, _ = checkpoint.resume_from(run_dir, jax.eval_shape(init, keys), check=same_run)
        _truncate_metrics(run_dir / METRICS_FILE, done_iterations)
    else:
        if existing is not None:
            raise UserError(f"{run_dir} already holds a run (checkpoint {existing}); resume it or choose another "
                            "folder")
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / METRICS_FILE).write_text("")
        state = init(keys)

    if done_iterations % config.iterations_per_chunk and done_iterations != config.num_iterations:
        raise UserError(f"checkpoint at iteration {done_iterations} is not on a chunk boundary of "
                        f"{config.iterations_per_chunk}")
    lengths = config.chunk_lengths()
    first_chunk = done_iterations // config.iterations_per_chunk
    with training_progress(progress) as bar, open(run_dir / METRICS_FILE, "a") as log:
        task = bar.add_task("train", total=config.num_iterations * config.batch_size,
                            completed=done_iterations * config.batch_size, rate="")
        for index in range(first_chunk, len(lengths)):
            chunks_run = index - first_chunk + 1  # chunks of this call, this one included
            length = lengths[index]
            started = time.perf_counter()
            state, metrics = seeds_chunk_function(trainer, length)(state)
            host = jax.device_get(metrics)
            elapsed = time.perf_counter() - started
            log.writelines(json.dumps(line) + "\n" for line in metric_lines(host, seeds))
            log.flush()
            iteration = int(np.asarray(host["charts/train_iterations"])[0, -1])
            last = index == len(lengths) - 1 or (stop_after_chunks is not None and chunks_run >= stop_after_chunks)
            if last or chunks_run % checkpoint_every == 0:
                checkpoint.save_checkpoint(run_dir, iteration, state, config, run_info)
            rate = length * config.batch_size * len(seeds) / elapsed
            bar.update(task, advance=length * config.batch_size, rate=f"{rate:,.0f} steps/s (x{len(seeds)} seeds)")
            if on_chunk is not None:
                on_chunk(state, host, iteration)
            if stop_after_chunks is not None and chunks_run >= stop_after_chunks:
                break
    return state
