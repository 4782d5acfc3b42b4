"""The rich progress bars of vsfl's long jobs, in one style (this module imports only rich).

    with progress_bar("[bold]score", field="info", console=console) as bar:
        task = bar.add_task("score", total=n, info="")
        ...

Columns, left to right: the label, the bar, done/total, the unit, the task's `field`, elapsed
time, "ETA" and time remaining (each optional but the first three).
"""

from __future__ import annotations

from collections.abc import Callable

from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)


def progress_bar(label: str = "{task.description}", *, unit: str | None = None, field: str | None = "rate",
                 elapsed: bool = True, remaining: bool = True, console=None, enabled: bool = True) -> Progress:
    """A rich `Progress` (see the module docstring). `label` may use the task's fields (the
    default shows its description); `field` names a task field shown after the counts (None:
    none); "ETA" precedes the time remaining when the elapsed time is shown. `enabled=False`
    draws nothing."""
    columns = [TextColumn(label), BarColumn(), MofNCompleteColumn()]
    if unit is not None:
        columns.append(TextColumn(unit))
    if field is not None:
        columns.append(TextColumn(f"{{task.fields[{field}]}}"))
    if elapsed:
        columns.append(TimeElapsedColumn())
    if remaining:
        if elapsed:
            columns.append(TextColumn("ETA"))
        columns.append(TimeRemainingColumn())
    return Progress(*columns, console=console, disable=not enabled, transient=False)


def rate_advance(bar: Progress, task: TaskID, unit: str, field: str = "rate",
                 start_on_first: bool = False) -> Callable[[int], None]:
    """`advance(n)`: advance `task` by n and show its mean rate ("1,234 <unit>/s") in `field`.

    `start_on_first` (a task added with ``start=False``): its clock starts at the first call,
    and the rate counts only what came after it, so the first call's work (which may include a
    compile) is in the count but not in the rate."""
    before = [0]  # what the rate leaves out

    def advance(n: int) -> None:
        if start_on_first and bar.tasks[task].start_time is None:
            bar.start_task(task)
            bar.advance(task, n)
            before[0] = n
            return
        bar.advance(task, n)
        t = bar.tasks[task]
        if t.elapsed:
            bar.update(task, **{field: f"{(t.completed - before[0]) / t.elapsed:,.0f} {unit}/s"})

    return advance


def training_progress(enabled: bool, label: str = "train") -> Progress:
    """The progress bar of a training run: training steps done of the total, steps/s (the
    task's `rate` field), elapsed time and ETA. `enabled=False` draws nothing."""
    return progress_bar(f"[bold]{label}", unit="train steps", field="rate", enabled=enabled)
