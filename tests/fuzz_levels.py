"""Seeded random levels and plans for the fuzz tests (`tests/test_fuzz.py`).

`random_level(rng, ...)` draws a level the jax backend can run (one ball, 1 to 11 static blocks,
up to 6 of them eliminable) with every field inside the valid ranges of `docs/input.md`;
`clear=True` keeps redrawing the ball until it starts clear of every block (the case on which
the backends are promised to agree). `random_plan` draws clicks on the level's eliminable
blocks on the 60 Hz frame grid, repeats and same-frame clicks included.
"""

from __future__ import annotations

import math

import numpy as np

from vsfl import constants as C
from vsfl.game.level import MAX_BALL_RADIUS, MIN_BALL_RADIUS, MIN_BLOCK_LENGTH, Level


def _segment_distance(p, a, b) -> float:
    (px, py), (ax, ay), (bx, by) = p, a, b
    dx, dy = bx - ax, by - ay
    t = max(0.0, min(1.0, ((px - ax) * dx + (py - ay) * dy) / (dx * dx + dy * dy)))
    return math.hypot(px - ax - t * dx, py - ay - t * dy)


def starts_clear(level: Level) -> bool:
    x, y, r = level.balls[0]
    return all(_segment_distance((x, y), a, b) >= r + C.BLOCK_RADIUS for a, b in level.blocks)


def _block(rng: np.random.Generator):
    world = C.WORLD_SIZE
    while True:
        cx, cy = rng.uniform(0, world, 2)
        length = float(np.exp(rng.uniform(math.log(MIN_BLOCK_LENGTH), math.log(world))))
        angle = float(rng.choice([0.0, math.pi / 2, rng.uniform(-0.5, 0.5), rng.uniform(0, math.pi)]))
        dx, dy = 0.5 * length * math.cos(angle), 0.5 * length * math.sin(angle)
        a = (round(float(np.clip(cx - dx, 0, world)), 2), round(float(np.clip(cy - dy, 0, world)), 2))
        b = (round(float(np.clip(cx + dx, 0, world)), 2), round(float(np.clip(cy + dy, 0, world)), 2))
        if math.dist(a, b) >= MIN_BLOCK_LENGTH:
            return a, b


def random_radius(rng: np.random.Generator) -> float:
    """Log-uniform over the valid radii, so that small and large balls are both common."""
    return round(float(np.exp(rng.uniform(math.log(MIN_BALL_RADIUS), math.log(MAX_BALL_RADIUS)))), 2)


def _ball_position(rng: np.random.Generator, blocks, r: float) -> tuple[float, float]:
    """Uniform in the world, or (half the time) just above a point of a random block, so that
    the ball lands on it and rolls, rests or is stopped by the blocks around it."""
    world = C.WORLD_SIZE
    if rng.random() < 0.5:
        (ax, ay), (bx, by) = blocks[int(rng.integers(len(blocks)))]
        t = rng.uniform(0, 1)
        gap = r + C.BLOCK_RADIUS + float(rng.exponential(5.0))
        x, y = ax + t * (bx - ax), ay + t * (by - ay) - gap
    else:
        x, y = rng.uniform(0, world, 2)
    return round(float(np.clip(x, 0, world)), 2), round(float(np.clip(y, 0, world)), 2)


def random_level(rng: np.random.Generator, clear: bool = True, radius: float | None = None,
                 max_tries: int = 50) -> Level:
    """A random valid level (see the module docstring); `radius` fixes the ball's radius."""
    while True:
        n = int(rng.integers(1, C.MAX_OBJECTS))
        blocks = tuple(_block(rng) for _ in range(n))
        n_eli = int(rng.integers(0, min(n, C.MAX_ELIMINABLE) + 1))
        eli_idx = set(rng.choice(n, n_eli, replace=False).tolist())
        eli = tuple(int(i in eli_idx) for i in range(n)) + (0,)
        for _ in range(max_tries):
            r = random_radius(rng) if radius is None else radius
            x, y = _ball_position(rng, blocks, r)
            level = Level(blocks, ((x, y, r),), eli, (0,) * n + (1,))
            if not clear or starts_clear(level):
                return level


def random_plan(rng: np.random.Generator, level: Level, max_clicks: int = 8) -> list[list[float]]:
    """Clicks on eliminable blocks at random frames in the first 10 s (sorted or not)."""
    eli = level.eliminable_blocks
    if not eli:
        return []
    plan = []
    for _ in range(int(rng.integers(0, max_clicks + 1))):
        frame = int(rng.integers(0, 10 * C.PHYSICS_FPS))
        plan.append([frame / C.PHYSICS_FPS, int(rng.choice(eli))])
    if plan and rng.random() < 0.3:
        plan.append(list(plan[0]))  # a repeated click
    return plan
