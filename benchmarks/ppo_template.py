"""Learning works: plain PPO (Table C.1 settings) on the thesis template until a target success.

    python benchmarks/ppo_template.py --out runs/ppo-template [--steps 5000000] [--lr 2.5e-4]

It runs `vsfl.ppo.train.make_train(config)` through the loop of `vsfl train`
(`vsfl.experiments.loop.run_loop`: metrics.jsonl, checkpoints, --resume). Before training and
after every chunk it evaluates the policy on the template: greedy (one episode: the game is
deterministic) and stochastic (256 sampled episodes), prints both with the training steps and
wall-clock minutes, appends them to <out>/eval.jsonl, and stops once both reach --target.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax

from vsfl.experiments.loop import METRICS_FILE, Program, run_loop
from vsfl.game.builtin import template
from vsfl.game.level_arrays import from_level
from vsfl.ppo.config import PPOConfig
from vsfl.ppo.scoring import make_evaluate
from vsfl.ppo.train import make_train, seed_keys


class Reached(Exception):
    pass


def last_metrics(run_dir: Path) -> dict:
    """The newest line of the run's metrics.jsonl ({} before the first chunk)."""
    lines = (run_dir / METRICS_FILE).read_text().splitlines()
    return json.loads(lines[-1]) if lines else {}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--steps", type=int, default=5_000_000)
    parser.add_argument("--lr", type=float, default=None)
    parser.add_argument("--epochs", type=int, default=None)
    parser.add_argument("--chunk", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--target", type=float, default=0.9)
    parser.add_argument("--resume", action="store_true")
    args = parser.parse_args()
    changes = {"total_timesteps": args.steps, "iterations_per_chunk": args.chunk}
    if args.lr is not None:
        changes["learning_rate"] = args.lr
    if args.epochs is not None:
        changes["update_epochs"] = args.epochs
    config = PPOConfig().replace(**changes)
    train = make_train(config)
    program = Program.from_train(train, [{"seed": args.seed}], lambda: train.init_lanes(seed_keys([args.seed])))
    out = Path(args.out)
    level = jax.tree.map(lambda x: x[None], from_level(template()))
    greedy = jax.jit(make_evaluate(config.env_params(), train.networks, greedy=True), static_argnums=3)
    stochastic = jax.jit(make_evaluate(config.env_params(), train.networks, greedy=False), static_argnums=3)
    started = time.perf_counter()

    def on_chunk(state, iteration, finished):
        params = jax.tree.map(lambda x: x[0], state.runner.params)
        g = float(greedy(params, jax.random.PRNGKey(iteration), level, 1)[0])
        s = float(stochastic(params, jax.random.PRNGKey(iteration), level, 256)[0])
        minutes = (time.perf_counter() - started) / 60
        metrics = last_metrics(out)
        line = {"iteration": iteration, "train_steps": int(state.runner.train_steps[0]), "minutes": minutes,
                "greedy_success": g, "stochastic_success": s,
                "train_success": metrics.get("charts/success_rate"), "epochs_run": metrics.get("losses/epochs_run")}
        print(json.dumps(line), flush=True)
        with open(out / "eval.jsonl", "a") as f:
            f.write(json.dumps(line) + "\n")
        if g >= args.target and s >= args.target:
            raise Reached

    try:
        run_loop(program, out, resume=args.resume, progress=False, on_chunk=on_chunk, extra_logs=("eval.jsonl",),
                 run_info={"method": "ppo", "level_source": "template", "seeds": [args.seed]})
    except Reached:
        print("reached the target", flush=True)


if __name__ == "__main__":
    main()
