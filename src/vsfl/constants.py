"""One source of truth for the constants of the I-PHYRE game (I-PHYRE 0.2.3, docs/references.md §2).

Every layer imports its world size, object limits, physical constants and colours from here.
Units: pixels, seconds, pixel/s^2; the world's origin is the top-left corner and y points down.
"""

from __future__ import annotations

# --- World -------------------------------------------------------------------------------------
WORLD_SIZE = 600.0
"""Width and height of the square world in pixels."""

TIME_LIMIT_S = 15.0
"""An episode is truncated after this many simulated seconds."""

# --- Object limits (they fix the observation and action shapes) --------------------------------
MAX_OBJECTS = 12
"""I-PHYRE's MAX_OBJ_NUM: rows in the observation (blocks first, then balls)."""

MAX_ELIMINABLE = 6
"""I-PHYRE's MAX_ELI_OBJ_NUM: clickable blocks; actions are a no-op plus one per slot."""

NUM_ACTIONS = MAX_ELIMINABLE + 1
OBJECT_FEATURES = 9
"""Per-object observation row: [x1, y1, x2, y2, r, eli, dynamic, joint, spring]."""

OBSERVATION_SIZE = MAX_OBJECTS * OBJECT_FEATURES + NUM_ACTIONS * 2  # 122

# --- Physics (I-PHYRE's pymunk settings) ---------------------------------------------------------
GRAVITY = (0.0, 100.0)
BLOCK_RADIUS = 10.0
"""Every block is a pymunk Segment of radius 10: a capsule 20 px thick."""

BALL_MASS = 1.0
BALL_FRICTION = 0.5
BALL_ELASTICITY = 0.1
BLOCK_FRICTION = 0.5
BLOCK_ELASTICITY = 0.1
DYNAMIC_BLOCK_MASS = 1.0

# pymunk (Chipmunk2D) space defaults that I-PHYRE leaves untouched.
SOLVER_ITERATIONS = 10
COLLISION_SLOP = 0.1
COLLISION_BIAS = (1.0 - 0.1) ** 60
"""Chipmunk's default: the fraction of overlap left uncorrected after one second."""
COLLISION_PERSISTENCE = 3
"""Chipmunk keeps a lost contact's cached impulses for this many steps."""

# Constraints (I-PHYRE's joints and springs).
SPRING_REST_LENGTH = 20.0
SPRING_STIFFNESS = 1.0
SPRING_DAMPING = 0.3

# --- Game timing and reward (thesis Table C.1, I-PHYRE 0.2.3) ----------------------------------
PHYSICS_FPS = 60
FRAME_SKIP = 6
"""Physics frames per environment step: 6 frames at 60 fps = 0.1 s, I-PHYRE's decision rate."""
ACTION_REPEAT = 4
"""Environment steps per policy decision; the click is applied once, at the decision's start."""

STEP_PENALTY_PER_SECOND = -1.0
"""I-PHYRE gives -1/fps per step at its fps, i.e. -1 per simulated second (-0.1 per 0.1 s)."""
ELIMINATION_REWARD = -10.0
SUCCESS_REWARD = 1000.0
REWARD_SCALE = 0.001

# --- Rendering (I-PHYRE's pygame colours, RGB) ---------------------------------------------------
BACKGROUND_COLOUR = (255, 255, 255)
ELIMINABLE_COLOUR = (164, 164, 164)
FIXED_COLOUR = (0, 0, 0)
DYNAMIC_COLOUR = (52, 152, 219)
BALL_COLOUR = (255, 0, 0)
BALL_ANGLE_LINE_COLOUR = (44, 62, 80)
"""pymunk's default shape outline colour: the line from a ball's centre to its rim."""
CONSTRAINT_COLOUR = (142, 68, 173)
