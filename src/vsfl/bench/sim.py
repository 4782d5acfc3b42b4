"""`vsfl bench sim`: simulator and environment throughput on the thesis template, with the
references measured in the same run.

Measured, each as the median of `repeats` timed calls after a warm-up call (compile time is
reported apart):

* JAX physics: frames/s at several batch sizes, each call running `frames_per_call` frames
  from the same start (random eliminations of the template's two eliminable blocks at t = 0,
  so balls fall, roll and collide); batches split over all local devices with `jax.pmap`.
* JAX env: policy decisions (agent steps) per second with uniformly random actions (drawn for
  the whole rollout at once) and auto-reset, a whole rollout of `decisions` steps per call.
* The pymunk backend (`PymunkGame` frames, `PymunkEnv` decisions), one environment.
* The `iphyre` package's own on-the-fly environment (fps = 10, one 0.1 s step per action):
  I-PHYRE's gym wrapper is not in the PyPI package, so it is rebuilt here exactly as its
  repository defines it (`IPHYRE_onthefly`: IPHYRE.step + float32 observation processing).

Every figure is also given as simulated seconds per wall second and as a ratio to iphyre's.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from vsfl import constants as C
from vsfl import native_build
from vsfl.game import env as E
from vsfl.game.builtin import TEMPLATE_NAME, template
from vsfl.game.level_arrays import from_level
from vsfl.game.pymunk_env import PymunkEnv, wrapper_observation
from vsfl.physics import jax_sim
from vsfl.physics import native as physics_native
from vsfl.physics.pymunk_backend import PymunkGame


@dataclasses.dataclass
class Measurement:
    name: str
    batch: int
    unit: str  # "frames" or "steps"
    per_second: float
    sim_seconds_per_second: float
    compile_s: float | None = None


def _median_rate(call: Callable[[], object], work: float, repeats: int) -> tuple[float, float]:
    """(work per second, seconds per call) over `repeats` timed calls (median)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(call())
        times.append(time.perf_counter() - start)
    median = float(np.median(times))
    return work / median, median


def _shard(tree, devices: int):
    return jax.tree.map(lambda x: x.reshape((devices, x.shape[0] // devices) + x.shape[1:]), tree)


def _template_batch(batch: int):
    level = from_level(template())
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), level)


def bench_physics(batch: int, frames_per_call: int, repeats: int, seed: int = 0, kernel: str = "auto") -> Measurement:
    """JAX physics frames/s on `batch` template scenes, with physics kernel `kernel`."""
    kernel = jax_sim.resolve_kernel(kernel)
    params = jax_sim.PhysicsParams(kernel=kernel)
    levels = _template_batch(batch)
    rng = np.random.default_rng(seed)
    # Remove each eliminable block (the ramp 0, the stopper 1) with probability 1/2 at the start,
    # every timed call runs from this start; a removed stopper lets the ball roll down the ramp.
    removed = rng.random((batch, 2)) < 0.5

    def init(level, rm):
        state = jax_sim.initial_state(level.ball[:2], level.block_exists)
        state = jax_sim.eliminate(state, jnp.where(rm[1], 1, -1))
        return jax_sim.eliminate(state, jnp.where(rm[0] & rm[1], 0, -1))

    def advance(state, level):
        scene = E.scene_of(level)
        return jax_sim.run_frames(state, scene, params, frames_per_call)[0]

    devices = jax.local_device_count()
    use_pmap = devices > 1 and batch % devices == 0
    states = jax.vmap(init)(levels, jnp.asarray(removed))
    if use_pmap:
        run = jax.pmap(jax.vmap(advance))
        states, levels = _shard(states, devices), _shard(levels, devices)
    else:
        run = jax.jit(jax.vmap(advance))
    start = time.perf_counter()
    jax.block_until_ready(run(states, levels))
    compile_s = time.perf_counter() - start

    # Every call starts from the same moving balls: the native kernel finishes a ball at rest
    # in closed form, so calls that continued from settled states would time that shortcut,
    # not the physics (the env benchmark below includes it as an env would see it).
    def call():
        return run(states, levels)

    rate, _ = _median_rate(call, batch * frames_per_call, repeats)
    return Measurement(f"jax physics ({kernel})", batch, "frames", rate, rate / C.PHYSICS_FPS, compile_s)


def bench_env(batch: int, decisions: int, repeats: int, seed: int = 0, kernel: str = "auto") -> Measurement:
    """JAX env agent steps/s: `batch` envs, random actions, auto-reset to the template."""
    kernel = jax_sim.resolve_kernel(kernel)
    params = E.EnvParams(kernel=kernel)
    level = from_level(template())

    def frames_of_rollout(key, state, env_level):
        # The rollout's random actions in one draw (a per-step key split and draw cost as much
        # as the env step itself without the physics).
        actions = jax.random.randint(key, (decisions,), 0, C.NUM_ACTIONS)

        def body(carry, action):
            state, frames = carry
            # The env's level from the loop-invariant argument, as `vsfl.ppo.rollout.make_play`
            # does: what depends on the level alone is computed once, outside the loop.
            state = state.replace(level=env_level)
            _obs, new_state, _, term, trunc, _info = E.step(key, state, action, params)
            ran = new_state.frame - state.frame
            _, reset_state = E.reset_to_level(key, level, params)
            # Auto-reset onto the same level: keep the level's leaves (see vsfl.ppo.rollout).
            reset_state = reset_state.replace(level=new_state.level)
            done = term | trunc
            new_state = jax.tree.map(lambda r, s: jnp.where(done, r, s), reset_state, new_state)
            return (new_state, frames + ran), None

        (state, frames), _ = jax.lax.scan(body, (state, jnp.int32(0)), actions)
        return state, frames

    devices = jax.local_device_count()
    keys = jax.random.split(jax.random.PRNGKey(seed), batch)
    _, states = jax.vmap(lambda k: E.reset_to_level(k, level, params))(keys)
    levels = states.level
    use_pmap = devices > 1 and batch % devices == 0
    if use_pmap:
        run = jax.pmap(jax.vmap(frames_of_rollout))
        keys, states, levels = _shard(keys, devices), _shard(states, devices), _shard(levels, devices)
    else:
        run = jax.jit(jax.vmap(frames_of_rollout))
    start = time.perf_counter()
    states, _frames = jax.block_until_ready(run(keys, states, levels))
    compile_s = time.perf_counter() - start
    holder = {"s": states, "frames": [], "calls": 0}
    fresh_keys = jax.jit(lambda i: jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), i), batch))

    def call():
        holder["calls"] += 1
        keys = fresh_keys(holder["calls"])
        keys = _shard(keys, devices) if use_pmap else keys
        holder["s"], frames = run(keys, holder["s"], levels)
        holder["frames"].append(frames)
        return holder["s"]

    rate, _ = _median_rate(call, batch * decisions, repeats)
    sim_frames = float(np.mean([np.sum(np.asarray(f)) for f in holder["frames"]]))
    sim_seconds_per_decision = sim_frames / C.PHYSICS_FPS / (batch * decisions)
    return Measurement(f"jax env ({kernel})", batch, "steps", rate, rate * sim_seconds_per_decision, compile_s)


def bench_pymunk_physics(seconds: float, seed: int = 0) -> Measurement:
    """PymunkGame frames/s on the template, one scene, random clicks (5% of frames)."""
    lv = template()
    game = PymunkGame(lv.blocks, lv.balls, lv.eli, lv.dynamic)
    rng = np.random.default_rng(seed)
    points = game.action_points()
    frames, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        click = points[int(rng.integers(C.NUM_ACTIONS))] if rng.random() < 0.05 else None
        game.step(click)
        frames += 1
        if game.solved() or game.frame >= C.TIME_LIMIT_S * C.PHYSICS_FPS:
            game.reset()
    rate = frames / (time.perf_counter() - start)
    return Measurement("pymunk physics", 1, "frames", rate, rate / C.PHYSICS_FPS)


def bench_pymunk_env(seconds: float, seed: int = 0) -> Measurement:
    """PymunkEnv decisions/s (same timing as the JAX env), random actions."""
    env = PymunkEnv(template())
    rng = np.random.default_rng(seed)
    env.reset()
    steps, frames, start = 0, 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        before = env.game.frame
        _, _, term, trunc, _ = env.step(int(rng.integers(C.NUM_ACTIONS)))
        frames += env.game.frame - before
        steps += 1
        if term or trunc:
            env.reset()
    elapsed = time.perf_counter() - start
    return Measurement("pymunk env", 1, "steps", steps / elapsed, frames / C.PHYSICS_FPS / elapsed)


class IphyreOnTheFly:
    """I-PHYRE's `IPHYRE_onthefly` gym env (its repository's IPHYREEnv.py; not in the PyPI
    wheel): fps 10, Discrete(7), observation = processed `get_all_property()`."""

    def __init__(self, game: str):
        from iphyre.simulator import IPHYRE

        self.fps = 10
        self.env = IPHYRE(game=game, fps=self.fps)
        self.iter_len = 0

    def reset(self):
        self.iter_len = 0
        obs = self.env.reset()
        self.action_list = self.env.get_action_space()
        return wrapper_observation(obs, self.action_list)

    def step(self, action: int):
        self.iter_len += 1
        obs, reward, terminated = self.env.step(self.action_list[action])
        truncated = self.iter_len >= 15 * self.fps
        return wrapper_observation(obs, self.action_list), reward, terminated, truncated, {}


def register_template_in_iphyre() -> str:
    """Make the template playable by `iphyre.simulator.IPHYRE` under its thesis name."""
    import iphyre.games as G

    G.PARAS[TEMPLATE_NAME] = template().to_dict()
    return TEMPLATE_NAME


def bench_iphyre(seconds: float, seed: int = 0) -> Measurement:
    """The iphyre package's on-the-fly env steps/s on the template, random actions."""
    env = IphyreOnTheFly(register_template_in_iphyre())
    rng = np.random.default_rng(seed)
    env.reset()
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        _, _, term, trunc, _ = env.step(int(rng.integers(C.NUM_ACTIONS)))
        steps += 1
        if term or trunc:
            env.reset()
    rate = steps / (time.perf_counter() - start)
    return Measurement("iphyre on-the-fly env", 1, "steps", rate, rate / env.fps)


def machine_description() -> str:
    scheduler = "on" if "concurrency_optimized_scheduler=true" in os.environ.get("XLA_FLAGS", "") else "off"
    return (f"{native_build.cpu_model()}, {os.cpu_count()} cores, {jax.local_device_count()} JAX "
            f"{jax.default_backend()} device(s), jax {jax.__version__}, XLA:CPU concurrency scheduler {scheduler}, "
            f"native physics kernel built for {physics_native.instruction_set()}")


def available_kernels() -> tuple[str, ...]:
    """The physics kernels this machine can run: native (when it builds) and xla."""
    return ("native", "xla") if jax_sim.native_kernel_usable() else ("xla",)


def run_bench_sim(batches=(1, 256, 4096, 16384), repeats: int = 5, reference_seconds: float = 5.0,
                  physics_seconds_per_call: float = 0.3, decisions: int = 38, log=print,
                  kernels: tuple[str, ...] | None = None) -> list[Measurement]:
    """All measurements, the JAX ones once per kernel of `kernels` (default: all available);
    `log` receives each as it is made."""
    kernels = available_kernels() if kernels is None else kernels
    results = []
    reference = bench_iphyre(reference_seconds)
    log(reference)
    results.append(reference)
    for m in (bench_pymunk_physics(reference_seconds), bench_pymunk_env(reference_seconds)):
        log(m)
        results.append(m)
    for kernel in kernels:
        # Size the calls so each takes a fraction of a second at the kernel's ballpark rate.
        ballpark = 30e6 if kernel == "native" else 5e6
        for batch in batches:
            frames = int(np.clip(physics_seconds_per_call * ballpark / batch, 24, 3000))
            m = bench_physics(batch, frames, repeats, kernel=kernel)
            log(m)
            results.append(m)
        for batch in batches:
            m = bench_env(batch, decisions if batch > 1 else 38 * 20, repeats, kernel=kernel)
            log(m)
            results.append(m)
    return results
