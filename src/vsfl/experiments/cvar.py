"""CVaR evaluation, as in the SFL paper (Rutherford et al., 2024, "No Regrets"): success on N
freshly generated levels of a generator, and its conditional value at risk: the mean success
over the worst alpha fraction of those levels, per seed.

    result = evaluate_cvar("runs/dr", generator="random", levels=10_000, episodes=10)
    result["lanes"][0]["cvar"]["0.1"]     # seed 0: mean success of its worst 10% of levels

Each lane (seed) is scored on its own worst levels (the worst alpha of seed 0 need not be seed
1's). The uniform random policy plays the same levels for the same number of episodes (the
grounding metric, `vsfl.grounding.sample_complexity`), so every CVaR stands next to the floor.
The levels are drawn with the generator's seed `level_seed` (the same levels for every run
compared), distinct from the seed of the episodes' random draws.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from vsfl.errors import UserError

DEFAULT_LEVELS = 10_000
DEFAULT_ALPHAS = (0.01, 0.05, 0.1, 0.2, 0.5, 1.0)
LEVEL_SEED = 12_345
"""The default seed of the generated levels: not 0, so that they are not the random generator's
first levels, which the DR curriculum of a run with seed 0 may have trained on."""


def cvar(rates: Sequence[float] | np.ndarray, alpha: float) -> float:
    """Mean of the ceil(alpha x n) lowest of `rates` (n of them, alpha in (0, 1])."""
    rates = np.sort(np.asarray(rates, dtype=float))
    if rates.size == 0:
        raise UserError("CVaR of no levels")
    if not 0.0 < alpha <= 1.0:
        raise UserError(f"--alpha must be in (0, 1], got {alpha}")
    worst = max(1, math.ceil(alpha * rates.size - 1e-9))
    return float(rates[:worst].mean())


def cvar_table(rates: np.ndarray, alphas: Sequence[float]) -> dict[str, float]:
    """{str(alpha): cvar(rates, alpha)} for each alpha."""
    return {str(a): cvar(rates, a) for a in alphas}


def evaluate_cvar(path: str | Path, generator: str = "random", levels: int = DEFAULT_LEVELS, episodes: int = 10,
                  alphas: Sequence[float] = DEFAULT_ALPHAS, seed: int = 0, level_seed: int = LEVEL_SEED,
                  progress: Callable[[int], None] | None = None,
                  policy_progress: Callable[[int], None] | None = None, chunk_size: int = 2048) -> dict:
    """CVaR of every lane of a checkpoint (a run folder's latest, or one checkpoint folder) on
    `levels` fresh levels of `generator`. The policy's episodes are played by one `Evaluator`
    (chunks of `chunk_size` envs); with `policy_progress` one chunk at a time, told of each
    chunk's (level, episode) pairs (`levels` x `episodes` in all, whatever the lanes), with the
    same results; `progress` is told of the random policy's episodes. Returns {"checkpoint", "iteration", "generator",
    "levels", "level_seed", "episodes", "alphas", "lanes": [{label, "mean", "cvar": {alpha:
    value}}], "random_policy": {"mean", "cvar"}, "success": per lane per level rates}."""
    import jax

    from vsfl.experiments.evaluate import Evaluator, lane_labels, lane_params
    from vsfl.experiments.testsets import level_set
    from vsfl.generators import sample_levels
    from vsfl.grounding.sample_complexity import random_policy_success
    from vsfl.ppo import checkpoint

    if levels < 1:
        raise UserError(f"--cvar-levels must be at least 1, got {levels}")
    for a in alphas:
        cvar([0.0], a)  # the range check, before any work
    config, networks, params, run_info = checkpoint.load_policy(path)
    root, iteration = checkpoint.locate(path)
    params = lane_params(params, run_info)
    lanes = lane_labels(run_info, int(jax.tree.leaves(params)[0].shape[0]))
    drawn = sample_levels(generator, level_seed, levels)
    test = level_set(f"{generator}-fresh", [(f"{generator}-{level_seed}-{i}", lv) for i, lv in enumerate(drawn)])
    evaluator = Evaluator(networks, config.env_params(), [test], episodes=episodes, chunk_size=chunk_size)
    success = evaluator(params, jax.random.PRNGKey(seed), progress=policy_progress)
    rates = success[test.name]
    random_policy = random_policy_success(drawn, rollouts=episodes, seed=seed, progress=progress)
    played = random_policy.successes >= 0
    random_rates = random_policy.successes[played] / episodes
    return {
        "checkpoint": str(root / str(iteration)), "iteration": iteration, "method": run_info.get("method"),
        "train_steps": run_info.get("train_steps"), "generator": generator, "levels": levels,
        "level_seed": level_seed, "episodes": episodes, "seed": seed, "alphas": list(alphas),
        "lanes": [{**label, "mean": float(rates[i].mean()), "cvar": cvar_table(rates[i], alphas)}
                  for i, label in enumerate(lanes)],
        "random_policy": {"mean": float(random_rates.mean()), "cvar": cvar_table(random_rates, alphas),
                          "levels_played": int(played.sum())},
        "success": rates.round(4).tolist(),
    }


def write_cvar(out_dir: str | Path, result: dict) -> list[Path]:
    """out_dir/cvar.json and out_dir/cvar.png (CVaR against alpha: one line per seed, their
    mean, and the random policy). Returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "cvar.json").write_text(json.dumps(result, indent=1) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    alphas = result["alphas"]
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    curves = np.array([[lane["cvar"][str(a)] for a in alphas] for lane in result["lanes"]])
    for curve in curves:
        ax.plot(alphas, curve, color="tab:blue", alpha=0.35, lw=1, label=None)
    ax.plot(alphas, curves.mean(axis=0), color="tab:blue", lw=2, marker="o", label=f"policy (mean of {len(curves)})")
    ax.plot(alphas, [result["random_policy"]["cvar"][str(a)] for a in alphas], color="gray", ls="--", marker="o",
            label="random policy")
    ax.set_xscale("log")
    ax.set_xlabel("alpha (worst fraction of levels)")
    ax.set_ylabel("CVaR of success")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"CVaR on {result['levels']:,} fresh {result['generator']} levels", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "cvar.png", dpi=120)
    plt.close(fig)
    return [out / "cvar.json", out / "cvar.png"]


def cvar_lines(result: dict) -> list[str]:
    """Markdown table lines: per seed and for the random policy, the mean and each CVaR."""
    alphas = result["alphas"]
    head = "| | mean | " + " | ".join(f"CVaR {a:g}" for a in alphas) + " |"
    lines = [head, "|---|" + "---:|" * (len(alphas) + 1)]
    for lane in result["lanes"]:
        label = ", ".join(f"{k} {v}" for k, v in lane.items() if k not in ("mean", "cvar"))
        lines.append(f"| {label} | {100 * lane['mean']:.1f}% | "
                     + " | ".join(f"{100 * lane['cvar'][str(a)]:.1f}%" for a in alphas) + " |")
    r = result["random_policy"]
    lines.append(f"| random policy | {100 * r['mean']:.1f}% | "
                 + " | ".join(f"{100 * r['cvar'][str(a)]:.1f}%" for a in alphas) + " |")
    return lines


__all__ = ["DEFAULT_ALPHAS", "DEFAULT_LEVELS", "cvar", "cvar_lines", "cvar_table", "evaluate_cvar", "write_cvar"]
