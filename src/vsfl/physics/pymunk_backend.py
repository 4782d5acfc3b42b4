"""The reference backend: the full I-PHYRE 0.2.3 game on pymunk 6.x.

`PymunkGame` builds the same pymunk space as `iphyre.simulator.IPHYRE` (same body order, same
shape parameters, same arithmetic), so its trajectories are bit-identical to the `iphyre`
package's for the same clicks (tested on all 40 of its games). It supports everything I-PHYRE
does: static and dynamic blocks, pin joints, damped springs, several balls, any fps.

Inputs are plain sequences (this layer knows nothing of `vsfl.game.Level`):
``blocks`` [[[x1, y1], [x2, y2]], ...], ``balls`` [[x, y, r], ...], ``eli`` and ``dynamic``
(per block then per ball), ``joints`` and ``springs`` ([[i, j], ...] over blocks then balls).

One `step()` is one `space.step(1 / fps)`; a click passed to `step` is applied first, as
I-PHYRE does.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from copy import deepcopy

import numpy as np
import pymunk

from vsfl import constants as C

if not pymunk.version.startswith("6."):
    raise ImportError(
        f"vsfl's reference backend needs pymunk 6.x (I-PHYRE 0.2.3 breaks on 7.x); found {pymunk.version}. "
        "Install it with: pip install 'pymunk==6.11.1'"
    )

NO_CLICK = (0.0, 0.0)


class PymunkGame:
    """One I-PHYRE episode on a pymunk space.

    Attributes mirror I-PHYRE's bookkeeping: `eli`, `dynamic` and `slots` (the observation row
    of each body still in the space) shrink as blocks are eliminated; `time_s` counts
    simulated seconds.
    """

    def __init__(
        self,
        blocks: Sequence,
        balls: Sequence,
        eli: Sequence[int],
        dynamic: Sequence[int],
        joints: Sequence = (),
        springs: Sequence = (),
        fps: int = C.PHYSICS_FPS,
    ):
        self.blocks = [[list(map(float, a)), list(map(float, b))] for a, b in blocks]
        self.balls = [list(map(float, b)) for b in balls]
        self.num_balls = len(self.balls)
        self._eli0 = list(eli)
        self._dynamic0 = list(dynamic)
        self._joints0 = [list(p) for p in joints]
        self._springs0 = [list(p) for p in springs]
        self.has_joints = len(self._joints0) > 0
        self.has_springs = len(self._springs0) > 0
        self.fps = fps
        self.dt = 1.0 / fps
        self.reset()

    # ------------------------------------------------------------------ construction
    def reset(self) -> None:
        """Start the episode again on a fresh space."""
        self.space = pymunk.Space()
        self.space.gravity = C.GRAVITY
        for (a, b), eli, dyn in zip(self.blocks, self._eli0, self._dynamic0):
            if dyn:
                self._add_dynamic_block(a, b)
            else:
                self._add_static_block(a, b)
        for x, y, r in self.balls:
            self._add_ball(x, y, r)
        bodies = self.space.bodies
        for i, j in self._joints0:
            self.space.add(pymunk.PinJoint(bodies[i], bodies[j]))
        for i, j in self._springs0:
            self.space.add(
                pymunk.DampedSpring(
                    bodies[i], bodies[j], (0, 0), (0, 0),
                    C.SPRING_REST_LENGTH, C.SPRING_STIFFNESS, C.SPRING_DAMPING,
                )
            )
        self.joints = deepcopy(self._joints0)
        self.springs = deepcopy(self._springs0)
        self.eli = list(self._eli0)
        self.dynamic = list(self._dynamic0)
        self.is_block = [1] * len(self.blocks) + [0] * self.num_balls
        self.slots = list(range(len(self.space.bodies)))
        self.frame = 0

    def _add_static_block(self, a, b) -> None:
        (x1, y1), (x2, y2) = a, b
        x, y = (x1 + x2) / 2, (y1 + y2) / 2
        body = pymunk.Body(body_type=pymunk.Body.STATIC)
        body.position = x, y
        shape = pymunk.Segment(body, (x1 - x, y1 - y), (x2 - x, y2 - y), C.BLOCK_RADIUS)
        shape.friction = C.BLOCK_FRICTION
        shape.elasticity = C.BLOCK_ELASTICITY
        self.space.add(body, shape)

    def _add_dynamic_block(self, a, b) -> None:
        (x1, y1), (x2, y2) = a, b
        x, y = (x1 + x2) / 2, (y1 + y2) / 2
        mass = C.DYNAMIC_BLOCK_MASS
        # I-PHYRE's moment: a zero-length segment of radius 10, whatever the block's length.
        moment = pymunk.moment_for_segment(mass, (0, 0), (0, 0), C.BLOCK_RADIUS)
        body = pymunk.Body(mass, moment)
        body.position = x, y
        shape = pymunk.Segment(body, (x1 - x, y1 - y), (x2 - x, y2 - y), C.BLOCK_RADIUS)
        shape.friction = C.BLOCK_FRICTION
        shape.elasticity = C.BLOCK_ELASTICITY
        self.space.add(body, shape)

    def _add_ball(self, x, y, r) -> None:
        mass = C.BALL_MASS
        body = pymunk.Body(mass, pymunk.moment_for_circle(mass, 0, r))
        body.position = x, y
        shape = pymunk.Circle(body, r)
        shape.elasticity = C.BALL_ELASTICITY
        shape.friction = C.BALL_FRICTION
        self.space.add(body, shape)

    # ------------------------------------------------------------------ game rules
    def click(self, point: Sequence[float]) -> int:
        """I-PHYRE's elimination rule: remove the first eliminable block (in the current body
        order) whose rectangle, end caps excluded, contains `point`. Returns the index of the
        removed body in the current order, or -1."""
        px, py = float(point[0]), float(point[1])
        for i, body in enumerate(self.space.bodies[: -self.num_balls]):
            shape = next(iter(body.shapes))
            x, y = body.position
            x1, x2 = x + shape.a[0], x + shape.b[0]
            y1, y2 = y + shape.a[1], y + shape.b[1]
            length = np.linalg.norm(np.array([x1, y1]) - np.array([x2, y2]))
            lv = np.array([x1 - x2, y1 - y2]) / length
            pv = np.array([px - x, py - y])
            cross = pv[0] * lv[1] - pv[1] * lv[0]
            if self.eli[i] == 1 and np.abs(np.dot(pv, lv)) < length / 2 and np.abs(cross) < C.BLOCK_RADIUS:
                self._remove(i, body, shape)
                return i
        return -1

    def _remove(self, i: int, body: pymunk.Body, shape: pymunk.Shape) -> None:
        self.space.remove(shape, body)
        for constraint in list(body.constraints):
            self.space.remove(constraint)
        for lst in (self.eli, self.slots, self.dynamic, self.is_block):
            lst.pop(i)
        for pairs in (self.joints, self.springs):
            pairs[:] = [p for p in pairs if i not in p]
            for p in pairs:
                p[:] = [k - 1 if k > i else k for k in p]

    def step(self, click: Sequence[float] | None = None) -> int:
        """Apply `click` (None or (0, 0) is no click), then advance one frame of 1/fps s.
        Returns the index of the eliminated body, or -1."""
        removed = -1
        if click is not None and (float(click[0]), float(click[1])) != NO_CLICK:
            removed = self.click(click)
        self.space.step(self.dt)
        self.frame += 1
        return removed

    @property
    def time_s(self) -> float:
        return self.frame * self.dt

    def solved(self) -> bool:
        """Every ball centre is below the bottom of the world (y > 600)."""
        return all(b.position[1] > C.WORLD_SIZE for b in self.space.bodies[-self.num_balls :])

    def ball_positions(self) -> np.ndarray:
        """(num_balls, 2) ball centres in pixels."""
        return np.array([tuple(b.position) for b in self.space.bodies[-self.num_balls :]])

    def ball_state(self) -> np.ndarray:
        """(num_balls, 6): x, y, vx, vy, angle, angular velocity."""
        return np.array(
            [(*b.position, *b.velocity, b.angle, b.angular_velocity) for b in self.space.bodies[-self.num_balls :]]
        )

    # ------------------------------------------------------------------ observation
    def object_rows(self) -> np.ndarray:
        """I-PHYRE's raw `get_all_property()`: (12, 9) float64 rows
        [x1, y1, x2, y2, r, eli, dynamic, joint, spring] in each object's original slot; removed
        objects leave a zero row. joint/spring hold the 1-based index of the last constraint
        that names the object."""
        rows = np.zeros((C.MAX_OBJECTS, C.OBJECT_FEATURES))
        for i, body in enumerate(self.space.bodies):
            rows[self.slots[i]] = self._row(body, i)
        return rows

    def _row(self, body: pymunk.Body, idx: int) -> list[float]:
        x, y = body.position
        shape = next(iter(body.shapes))
        if self.is_block[idx]:
            angle = body.angle
            ax, ay, bx, by = shape.a[0], shape.a[1], shape.b[0], shape.b[1]
            cos, sin = math.cos(angle), math.sin(angle)
            row = [
                x + (ax * cos - ay * sin), y + (ax * sin + ay * cos),
                x + (bx * cos - by * sin), y + (bx * sin + by * cos),
                C.BLOCK_RADIUS, self.eli[idx], self.dynamic[idx], 0, 0,
            ]
        else:
            row = [x, y, x, y, shape.radius, self.eli[idx], self.dynamic[idx], 0, 0]
        if self.has_joints:
            for j, pair in enumerate(self.joints, start=1):
                if idx in pair:
                    row[7] = j
        if self.has_springs:
            for j, pair in enumerate(self.springs, start=1):
                if idx in pair:
                    row[8] = j
        return row

    def action_points(self) -> list[list[float]]:
        """I-PHYRE's action list at the start of an episode: [0, 0] then the centre of each
        eliminable object in slot order, padded with [0, 0] to 7 entries."""
        fresh = PymunkGame(self.blocks, self.balls, self._eli0, self._dynamic0, self._joints0, self._springs0, self.fps)
        actions = [[0.0, 0.0]]
        for row in fresh.object_rows():
            if row[5] == 1:
                actions.append([(row[0] + row[2]) / 2, (row[1] + row[3]) / 2])
        actions += [[0.0, 0.0]] * (C.NUM_ACTIONS - len(actions))
        return actions
