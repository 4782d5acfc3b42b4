"""The Ray side of `vsfl sweep` (extra `ray`): one Ray task per (method, seed) of a planned sweep
(`vsfl.experiments.sweep.plan`), each `sweep.run_one` on some node of the cluster.

* Where: `address` None starts a Ray of this machine on 127.0.0.1 (no dashboard) with one CPU
  per free core (`free_cores`, or `tasks`), so one task per free core; "auto" or "HOST:PORT"
  joins a running cluster (`ray start --head` / `ray start --address HOST:PORT`), whose nodes
  say their own CPUs. A HOST:PORT that does not answer is one `UserError` line before Ray is
  asked.
* Tasks: 1 CPU each (`cpus_per_task`), a fresh worker process each (`max_calls=1`), retried
  by Ray up to `MAX_RETRIES` times when their worker or node dies; the retry resumes the run
  from its checkpoints (`run_one` is idempotent and holds the run's lock). A task that fails
  for a reason of its own (a `UserError`: a diverged run, a damaged checkpoint) is not
  retried: `run_sweep` goes on with the other runs and reports it. Each task runs with the
  driver's OMP_NUM_THREADS, not the 1 Ray gives a 1-CPU task (`sweep`'s docstring, "Threads").
* Progress: runs done of the sweep's total (finished runs count as done from the start), with
  the last run that ended.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Sequence
from pathlib import Path

from vsfl.errors import UserError
from vsfl.experiments.sweep import PlannedRun, driver_threads, run_one
from vsfl.progress import progress_bar

MAX_RETRIES = 3
"""Times Ray runs a task again after its worker process or node died."""
CONNECT_TIMEOUT_S = 5.0


def require_ray():
    try:
        import ray
    except ImportError:
        raise UserError("vsfl sweep needs Ray: pip install 'vsfl[ray]'") from None
    return ray


def free_cores() -> int:
    """Cores of this process's CPU set less the 1-minute load average (rounded), at least 1."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores - round(os.getloadavg()[0]))


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def check_reachable(address: str) -> None:
    """Raise `UserError` when HOST:PORT does not accept a TCP connection ("auto" is Ray's to find)."""
    if address == "auto":
        return
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit():
        raise UserError(f"--address {address!r}: expected auto, HOST:PORT (a Ray head's GCS address) or "
                        "ray://HOST:PORT (its Ray Client server)")
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        raise UserError(f"--address {address}: no Ray cluster answers there ({exc.strerror or exc})") from None


def connect(address: str | None, tasks: int | None = None) -> str:
    """Start (address None) or join a Ray cluster; returns a description of it."""
    ray = require_ray()
    if address is not None and tasks is not None:
        raise UserError("tasks is for the Ray this process starts; a cluster's nodes say their own CPUs")
    if address is not None:
        check_reachable(address)
    options = dict(include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR)
    try:
        if address is None:
            cpus = tasks if tasks is not None else free_cores()
            ray.init(address="local", num_cpus=cpus, _node_ip_address="127.0.0.1", **options)
            return f"a local Ray on 127.0.0.1 with {cpus} CPU(s)"
        ray.init(address=address, **options)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise UserError(f"cannot connect to a Ray cluster at {address}: {_first_line(exc)}") from None
    resources = ray.cluster_resources()
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    return f"the Ray cluster at {address}: {len(nodes)} node(s), {resources.get('CPU', 0):g} CPU(s)"


def run_sweep(sweep_dir: str | Path, planned: Sequence[PlannedRun], *, address: str | None = None,
              tasks: int | None = None, cpus_per_task: float = 1.0, console=None,
              progress: bool = True) -> tuple[list[dict], list[tuple[str, str]]]:
    """Run every unfinished run of `planned` as a Ray task (module docstring) until each has
    ended. Returns (the tasks' results, [(run name, one-line reason)] of the runs that failed).
    Shuts down the driver's Ray connection (and the local Ray it started) at the end."""
    ray = require_ray()
    sweep_dir = Path(sweep_dir).resolve()
    todo = [p for p in planned if not p.finished]
    results: list[dict] = []
    failures: list[tuple[str, str]] = []
    if not todo:
        return results, failures

    def say(message: str) -> None:
        if console is not None:
            console.print(message, soft_wrap=True, highlight=False, markup=False)

    say(f"sweep: {len(todo)} of {len(planned)} run(s) to do on {connect(address, tasks)}")
    try:
        if ray.cluster_resources().get("CPU", 0) < cpus_per_task:
            say("note: the cluster has no node with a free CPU yet; the tasks wait for one to join")
        task = ray.remote(num_cpus=cpus_per_task, max_retries=MAX_RETRIES, max_calls=1)(run_one)
        environment = driver_threads()  # not Ray's OMP_NUM_THREADS=1: `sweep`'s docstring, "Threads"
        pending = {task.options(name=p.run.name).remote(str(sweep_dir), p.run, p.spec, p.pool, environment=environment): p
                   for p in todo}
        with progress_bar("[bold]sweep", unit="runs", field="info", console=console, enabled=progress) as bar:
            bar_task = bar.add_task("sweep", total=len(planned), completed=len(planned) - len(todo), info="")
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1, timeout=2.0)
                for ref in done:
                    run = pending.pop(ref).run
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayTaskError as exc:
                        cause = getattr(exc, "cause", None)
                        failures.append((run.name, _first_line(cause if cause is not None else exc)))
                        info = f"{run.name} failed"
                    except ray.exceptions.RayError as exc:  # the worker or node died more than MAX_RETRIES times
                        failures.append((run.name, f"{type(exc).__name__}: {_first_line(exc)}"))
                        info = f"{run.name} lost"
                    else:
                        results.append(result)
                        info = f"{run.name} {result['mode']} -> {'finished' if result['finished'] else 'stopped'}"
                    bar.update(bar_task, advance=1, info=info)
    finally:
        ray.shutdown()
    return results, failures
