"""Headless pictures of levels and rollouts: PNG of a level or a state, animated GIF of a
rollout, contact sheets of many levels. numpy and PIL only (no pygame, no display).

The picture is the one I-PHYRE shows: `space.debug_draw` of pymunk 6's pygame backend
(`pymunk.pygame_util.DrawOptions`) on a white 600 x 600 surface, with I-PHYRE's colours
(`vsfl.constants`): eliminable blocks gray, fixed blocks black, dynamic blocks blue, balls red
with a dark line from the centre to the rim at the ball's angle, joints and springs purple.
The rasterisation reimplements pygame 2.6's integer rules (filled circles, thick lines, filled
polygons, single-pixel lines, Wu anti-aliased lines for constraints), so at size 600 the
template renders pixel-identical to ``tests/data/hole_hard_reference.png``, the reference
renderer's picture of it. Shapes crossing the picture's edge are clipped pixel by pixel; pygame
clips thin lines geometrically first, so there a 1-px angle or constraint line may differ by a
pixel from pygame's.

Coordinates are world pixels (origin top-left, y down). A picture of ``size`` pixels scales
the 600 px world by ``size / 600`` before rounding to pixels, as pygame rounds world
coordinates (Python's `round`).

Draw order is pymunk's: moving shapes (balls, dynamic blocks) first, then static blocks in
config order, then joints and springs; a static block therefore hides a ball that overlaps it.
pymunk's contact-point marks (the red-orange ticks I-PHYRE shows where shapes touch) are solver
state, not part of the scene, and are not drawn.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from vsfl import constants as C
from vsfl.errors import UserError
from vsfl.game.level import Block, Level

Colour = tuple[int, int, int]
BallState = tuple[float, float, float]
"""(x, y, angle): a ball's centre in world pixels and its angle in radians (pymunk's
convention with y down: the angle line points to (x + r cos a, y + r sin a))."""

CAPTION_COLOUR: Colour = (0, 0, 0)
SHEET_COLOUR: Colour = (236, 236, 236)
"""Background of a contact sheet, between its tiles."""
TILE_BORDER_COLOUR: Colour = (170, 170, 170)

DOT_RADIUS = 5.0
"""pymunk draws each constraint anchor as a dot of this radius (world pixels)."""

# Chipmunk's zig-zag for a damped spring (cpSpaceDebugDraw's spring_verts, float32 literals):
# x runs 0..1 along the spring, y is the sideways offset in pixels.
_SPRING_VERTS = np.array(
    [
        (0.00, 0.0),
        (0.20, 0.0),
        (0.25, 3.0),
        (0.30, -6.0),
        (0.35, 6.0),
        (0.40, -6.0),
        (0.45, 6.0),
        (0.50, -6.0),
        (0.55, 6.0),
        (0.60, -6.0),
        (0.65, 6.0),
        (0.70, -3.0),
        (0.75, 6.0),
        (0.80, 0.0),
        (1.00, 0.0),
    ],
    dtype=np.float32,
).astype(np.float64)


# ============================================================================ rasteriser
class _Canvas:
    """An (H, W, 3) uint8 picture painted with pygame 2.6's integer rasterisation rules.

    Every method clips to the picture, so shapes may lie partly or wholly outside it.
    """

    def __init__(self, width: int, height: int, background: Colour):
        self.width, self.height = width, height
        self.pixels = np.empty((height, width, 3), dtype=np.uint8)
        self.pixels[:] = background

    # ------------------------------------------------------------------ spans and pixels
    def hspan(self, y: int, x1: int, x2: int, colour: Colour) -> None:
        """Pixels x1..x2 (inclusive, either order) of row y."""
        if not 0 <= y < self.height:
            return
        lo, hi = max(min(x1, x2), 0), min(max(x1, x2), self.width - 1)
        if lo <= hi:
            self.pixels[y, lo : hi + 1] = colour

    def vspan(self, x: int, y1: int, y2: int, colour: Colour) -> None:
        """Pixels y1..y2 (inclusive, either order) of column x."""
        if not 0 <= x < self.width:
            return
        lo, hi = max(min(y1, y2), 0), min(max(y1, y2), self.height - 1)
        if lo <= hi:
            self.pixels[lo : hi + 1, x] = colour

    def pixel(self, x: int, y: int, colour: Colour) -> None:
        if 0 <= x < self.width and 0 <= y < self.height:
            self.pixels[y, x] = colour

    def blend(self, x: int, y: int, colour: Colour, brightness: float) -> None:
        """pygame's anti-aliasing blend, in float32 as pygame computes it."""
        if 0 <= x < self.width and 0 <= y < self.height:
            b = np.float32(brightness)
            background = self.pixels[y, x].astype(np.float32)
            mixed = b * np.asarray(colour, np.float32) + (np.float32(1.0) - b) * background
            self.pixels[y, x] = mixed.astype(np.uint8)  # truncation, as pygame's (Uint8) cast

    # ------------------------------------------------------------------ primitives
    def filled_circle(self, x0: int, y0: int, radius: int, colour: Colour) -> None:
        """pygame.draw.circle(..., width=0): a midpoint circle 2 * radius pixels across."""
        if radius < 1 or x0 + radius < 0 or y0 + radius < 0 or x0 - radius >= self.width or y0 - radius >= self.height:
            return
        f, ddf_x, ddf_y, x, y = 1 - radius, 0, -2 * radius, 0, radius
        while x < y:
            if f >= 0:
                y -= 1
                ddf_y += 2
                f += ddf_y
            x += 1
            ddf_x += 2
            f += ddf_x + 1
            if f >= 0:
                self.hspan(y0 + y - 1, x0 - x, x0 + x - 1, colour)
                self.hspan(y0 - y, x0 - x, x0 + x - 1, colour)
            self.hspan(y0 + x - 1, x0 - y, x0 + y - 1, colour)
            self.hspan(y0 - x, x0 - y, x0 + y - 1, colour)

    def line(self, x1: int, y1: int, x2: int, y2: int, colour: Colour, width: int = 1) -> None:
        """pygame.draw.line: Bresenham; a width > 1 line is a run of spans `width` pixels long
        across the line's minor axis (flat ends)."""
        if width < 1:
            return
        if width == 1:
            for x, y in _bresenham(x1, y1, x2, y2):
                self.pixel(x, y, colour)
            return
        if x1 == x2 and y1 == y2:  # pygame would loop forever here; one span is what it means
            half = width // 2
            self.hspan(y1, x1 - half + 1 - width % 2, x1 + half, colour)
            return
        low = 1 - width % 2  # an even width puts its extra pixel on the high side
        half = width // 2
        across_x = abs(x1 - x2) <= abs(y1 - y2)
        if across_x:
            if (
                max(x1, x2) + half < 0
                or min(x1, x2) - half >= self.width
                or max(y1, y2) < 0
                or min(y1, y2) >= self.height
            ):
                return
        elif (
            max(x1, x2) < 0 or min(x1, x2) >= self.width or max(y1, y2) + half < 0 or min(y1, y2) - half >= self.height
        ):
            return
        dx, sx = abs(x2 - x1), (1 if x1 < x2 else -1)
        dy, sy = abs(y2 - y1), (1 if y1 < y2 else -1)
        err = _c_half(dx if dx > dy else -dy)
        end_x, end_y = x2, y2
        if across_x:
            while y1 != end_y + sy:
                self.hspan(y1, x1 - half + low, x1 + half, colour)
                e2 = err
                if e2 > -dx:
                    err -= dy
                    x1 += sx
                if e2 < dy:
                    err += dx
                    y1 += sy
        else:
            while x1 != end_x + sx:
                self.vspan(x1, y1 - half + low, y1 + half, colour)
                e2 = err
                if e2 > -dx:
                    err -= dy
                    x1 += sx
                if e2 < dy:
                    err += dx
                    y1 += sy

    def filled_polygon(self, points: Sequence[tuple[int, int]], colour: Colour) -> None:
        """pygame.draw.polygon(..., width=0): scanline fill, intersections floored."""
        xs = [p[0] for p in points]
        ys = [p[1] for p in points]
        n = len(points)
        miny, maxy = min(ys), max(ys)
        if miny == maxy:
            self.hspan(miny, min(xs), max(xs), colour)
            return
        for y in range(max(miny, 0), min(maxy, self.height - 1) + 1):
            crossings = []
            for i in range(n):
                j = i - 1 if i else n - 1
                ya, yb = ys[j], ys[i]
                if ya < yb:
                    xa, xb = xs[j], xs[i]
                elif ya > yb:
                    ya, yb, xa, xb = ys[i], ys[j], xs[i], xs[j]
                else:
                    continue
                if ya <= y < yb or (y == maxy and yb == maxy):
                    crossings.append(math.floor(np.float32((y - ya) * (xb - xa)) / np.float32(yb - ya)) + xa)
            crossings.sort()
            for k in range(0, len(crossings) - 1, 2):
                self.hspan(y, crossings[k], crossings[k + 1], colour)
        for i in range(n):  # horizontal edges strictly inside the y range
            j = i - 1 if i else n - 1
            if miny < ys[i] < maxy and ys[j] == ys[i]:
                self.hspan(ys[i], xs[i], xs[j], colour)

    def aaline(self, x_from: float, y_from: float, x_to: float, y_to: float, colour: Colour) -> None:
        """pygame.draw.aaline (blend on): Xiaolin Wu's line in float32, as pygame 2.6 draws it."""
        f32 = np.float32
        fx, fy, tx, ty = f32(x_from), f32(y_from), f32(x_to), f32(y_to)
        dx, dy = tx - fx, ty - fy
        if abs(dx) < 1e-4 and abs(dy) < 1e-4:
            self.blend(math.floor(fx + 0.5), math.floor(fy + 0.5), colour, 1.0)
            return
        clip_left, clip_right = f32(-1.0), f32(self.width)
        clip_top, clip_bottom = f32(-1.0), f32(self.height)
        steep = abs(dx) < abs(dy)
        if steep:
            fx, fy, tx, ty, dx, dy = fy, fx, ty, tx, dy, dx
            clip_left, clip_top, clip_right, clip_bottom = clip_top, clip_left, clip_bottom, clip_right
        if dx < 0:
            fx, tx, fy, ty, dx, dy = tx, fx, ty, fy, -dx, -dy
        if tx <= clip_left or fx >= clip_right:
            return
        gradient = f32(dy / dx)
        if fx < clip_left:
            fy += gradient * (clip_left - fx)
            fx = clip_left
        if tx > clip_right:
            ty += gradient * (clip_right - tx)
            tx = clip_right
        if gradient > 0:
            if ty <= clip_top or fy >= clip_bottom:
                return
            if fy < clip_top:
                fx += (clip_top - fy) / gradient
                fy = clip_top
            if ty > clip_bottom:
                tx += (clip_bottom - ty) / gradient
                ty = clip_bottom
        else:
            if fy <= clip_top or ty >= clip_bottom:
                return
            if fy > clip_bottom:
                fx += (clip_bottom - fy) / gradient
                fy = clip_bottom
            if ty < clip_top:
                tx += (clip_top - ty) / gradient
                ty = clip_top
        # Shifted one pixel down so that int() floors; pixels are drawn one higher.
        fy += f32(1.0)
        ty += f32(1.0)

        def put(major: int, minor: int, brightness: float) -> None:
            if steep:
                self.blend(minor, major, colour, brightness)
            else:
                self.blend(major, minor, colour, brightness)

        x_start = int(fx)
        y_end = intersect = f32(fy + gradient * (x_start - fx))
        if tx > clip_left + 1:
            gap = f32(1 + x_start - fx)
            brightness = f32(y_end - int(y_end))
            if int(y_end) < y_end:
                put(x_start, int(y_end), brightness * gap)
            put(x_start, int(y_end) - 1, (f32(1) - brightness) * gap)
            intersect += gradient
            x_start += 1
        x_end = math.ceil(tx)
        if fx < clip_right - 1:
            y_end = f32(ty + gradient * (x_end - tx))
            gap = f32(1 - x_end + tx)
            brightness = f32(y_end - int(y_end))
            if int(y_end) < y_end:
                put(x_end, int(y_end), brightness * gap)
            put(x_end, int(y_end) - 1, (f32(1) - brightness) * gap)
        for major in range(x_start, x_end):
            minor = int(intersect)
            brightness = f32(1) - intersect + minor
            put(major, minor - 1, brightness)
            if minor < intersect:
                put(major, minor, f32(1) - brightness)
            intersect += gradient


def _c_half(value: int) -> int:
    """C's `value / 2` for ints (truncates toward zero)."""
    return -((-value) // 2) if value < 0 else value // 2


def _bresenham(x1: int, y1: int, x2: int, y2: int) -> Iterable[tuple[int, int]]:
    """pygame's single-pixel line, both end points included."""
    if x1 == x2 and y1 == y2:
        yield x1, y1
        return
    dx, sx = abs(x2 - x1), (1 if x1 < x2 else -1)
    dy, sy = abs(y2 - y1), (1 if y1 < y2 else -1)
    err = _c_half(dx if dx > dy else -dy)
    while x1 != x2 or y1 != y2:
        yield x1, y1
        e2 = err
        if e2 > -dx:
            err -= dy
            x1 += sx
        if e2 < dy:
            err += dx
            y1 += sy
    yield x2, y2


# ============================================================================ pymunk's shapes
class _Painter:
    """pymunk.pygame_util.DrawOptions on a `_Canvas`, world coordinates scaled by `scale`."""

    def __init__(self, canvas: _Canvas, scale: float):
        self.canvas = canvas
        self.scale = scale

    def _pixel(self, x: float, y: float) -> tuple[int, int]:
        return round(x * self.scale), round(y * self.scale)

    def ball(self, x: float, y: float, angle: float, radius: float) -> None:
        """draw_circle: a filled disc, then a line from the centre to the rim at `angle`
        (2 px wide for a radius over 20 px, else 1 px)."""
        # pymunk's debug draw measures the radius as (x + r) - x, float noise included; the
        # noise decides the line's width for a 20 px ball.
        radius_px = ((x + radius) - x) * self.scale
        centre = self._pixel(x, y)
        self.canvas.filled_circle(*centre, round(radius_px), C.BALL_COLOUR)
        rim = self._pixel(x + radius * math.cos(angle), y + radius * math.sin(angle))
        self.canvas.line(*centre, *rim, C.BALL_ANGLE_LINE_COLOUR, 2 if radius_px > 20 else 1)

    def capsule(self, a: tuple[float, float], b: tuple[float, float], colour: Colour) -> None:
        """draw_fat_segment: a thick line, a quadrilateral offset by pygame's (sign-less)
        normal, and a disc at each end."""
        radius = ((a[0] + C.BLOCK_RADIUS) - a[0]) * self.scale  # measured as pymunk's debug draw does
        p1, p2 = self._pixel(*a), self._pixel(*b)
        thickness = round(max(1.0, radius * 2))
        self.canvas.line(*p1, *p2, colour, thickness)
        if thickness <= 2:
            return
        normal = [abs(p2[1] - p1[1]), abs(p2[0] - p1[0])]
        if normal == [0, 0]:
            return
        factor = radius / math.hypot(*normal)
        ox, oy = round(normal[0] * factor), round(normal[1] * factor)
        quad = [(p1[0] - ox, p1[1] - oy), (p1[0] + ox, p1[1] + oy), (p2[0] + ox, p2[1] + oy), (p2[0] - ox, p2[1] - oy)]
        self.canvas.filled_polygon(quad, colour)
        self.canvas.filled_circle(*p1, round(radius), colour)
        self.canvas.filled_circle(*p2, round(radius), colour)

    def dot(self, x: float, y: float) -> None:
        self.canvas.filled_circle(*self._pixel(x, y), round(DOT_RADIUS * self.scale), C.CONSTRAINT_COLOUR)

    def thin_segment(self, a: tuple[float, float], b: tuple[float, float]) -> None:
        self.canvas.aaline(*self._pixel(*a), *self._pixel(*b), C.CONSTRAINT_COLOUR)

    def pin_joint(self, a: tuple[float, float], b: tuple[float, float]) -> None:
        self.dot(*a)
        self.dot(*b)
        self.thin_segment(a, b)

    def spring(self, a: tuple[float, float], b: tuple[float, float]) -> None:
        """Chipmunk's spring drawing: a zig-zag from a to b whose teeth are 6 px high."""
        self.dot(*a)
        self.dot(*b)
        dx, dy = b[0] - a[0], b[1] - a[1]
        length = math.hypot(dx, dy)
        if length == 0:
            return
        inv = 1.0 / length
        # Chipmunk's rotation: along-axis scaled by the length, sideways axis by 1 px.
        points = [(u * dx + v * (-dy * inv) + a[0], u * dy + v * (dx * inv) + a[1]) for u, v in _SPRING_VERTS]
        for p, q in itertools.pairwise(points):
            self.thin_segment(p, q)


# ============================================================================ states and levels
@dataclasses.dataclass(frozen=True)
class Frame:
    """One moment of a rollout, as `render_rollout_gif` draws it.

    balls: (x, y, angle) per ball, world pixels and radians; None keeps the level's start.
    removed: indices into `level.blocks` of the blocks eliminated so far.
    blocks: current end points of every block (dynamic blocks move); None keeps the level's.
    caption: text written in the top-left corner (e.g. "t = 2.4 s", "solved").
    """

    balls: tuple[BallState, ...] | None = None
    removed: frozenset[int] = frozenset()
    blocks: tuple[Block, ...] | None = None
    caption: str | None = None

    @classmethod
    def coerce(cls, value: Any) -> Frame:
        """A `Frame` from a Frame, a mapping with the same keys, or a (balls, removed[,
        caption]) tuple."""
        if isinstance(value, Frame):
            return value
        if isinstance(value, Mapping):
            unknown = set(value) - {"balls", "removed", "blocks", "caption"}
            if unknown:
                raise ValueError(f"frame: unknown key {min(unknown)!r}")
            return cls(
                balls=None if value.get("balls") is None else tuple(tuple(b) for b in value["balls"]),
                removed=frozenset(int(i) for i in value.get("removed", ())),
                blocks=None if value.get("blocks") is None else tuple(tuple(map(tuple, b)) for b in value["blocks"]),
                caption=value.get("caption"),
            )
        if isinstance(value, Sequence) and 2 <= len(value) <= 3:
            caption = value[2] if len(value) == 3 else None
            return cls(
                balls=tuple(tuple(b) for b in value[0]), removed=frozenset(int(i) for i in value[1]), caption=caption
            )
        raise ValueError(
            f"frame: expected a Frame, a mapping or (balls, removed[, caption]), got {type(value).__name__}"
        )


def render_level(
    level: Level,
    ball_states: Sequence[Sequence[float]] | None = None,
    removed: Iterable[int] = (),
    size: int = 600,
    block_states: Sequence[Block] | None = None,
) -> Image.Image:
    """An RGB `size` x `size` picture of `level`, or of a state of it.

    ball_states: per ball (x, y, angle) or (x, y) (angle 0), overriding the level's start.
    removed: indices into `level.blocks` not drawn (eliminated), nor their joints and springs.
    block_states: per block its current ((x1, y1), (x2, y2)), overriding the level's.
    Raises `UserError` when a state does not fit the level or holds a non-finite number.
    """
    if size < 1:
        raise UserError(f"render: size must be a positive number of pixels, got {size}")
    blocks = _checked_blocks(level, block_states)
    balls = _checked_balls(level, ball_states)
    removed = frozenset(int(i) for i in removed)
    bad = sorted(i for i in removed if not 0 <= i < level.num_blocks)
    if bad:
        raise UserError(f"render: removed block {bad[0]} does not exist (the level has {level.num_blocks} blocks)")

    canvas = _Canvas(size, size, C.BACKGROUND_COLOUR)
    painter = _Painter(canvas, size / C.WORLD_SIZE)
    n_blocks = level.num_blocks
    dynamic = [i < len(level.dynamic) and level.dynamic[i] == 1 for i in range(n_blocks)]
    eliminable = [i < len(level.eli) and level.eli[i] == 1 for i in range(n_blocks)]
    for (x, y, angle), (_, _, radius) in zip(balls, level.balls, strict=True):
        painter.ball(x, y, angle, radius)
    if block_states is None:
        # pymunk places a block's body at its centre and its end points relative to it, so it
        # draws the end points as centre + (end - centre), which rounds ties like pygame does.
        blocks = [_via_centre(a, b) for a, b in blocks]
    for i in range(n_blocks):
        if dynamic[i] and i not in removed:
            painter.capsule(*blocks[i], C.DYNAMIC_COLOUR)
    for i in range(n_blocks):
        if not dynamic[i] and i not in removed:
            painter.capsule(*blocks[i], C.ELIMINABLE_COLOUR if eliminable[i] else C.FIXED_COLOUR)

    def anchor(index: int) -> tuple[float, float] | None:
        """A constraint's anchor: the centre of its object (pymunk's body position)."""
        if index < n_blocks:
            (x1, y1), (x2, y2) = blocks[index]
            return ((x1 + x2) / 2.0, (y1 + y2) / 2.0)
        if index - n_blocks < len(balls):
            return balls[index - n_blocks][:2]
        return None

    for pairs, draw in ((level.joints, painter.pin_joint), (level.springs, painter.spring)):
        for i, j in pairs:
            if i in removed or j in removed:
                continue
            a, b = anchor(i), anchor(j)
            if a is not None and b is not None:
                draw(a, b)
    return Image.fromarray(canvas.pixels, "RGB")


def _via_centre(a: tuple[float, float], b: tuple[float, float]) -> Block:
    cx, cy = (a[0] + b[0]) / 2, (a[1] + b[1]) / 2
    return ((cx + (a[0] - cx), cy + (a[1] - cy)), (cx + (b[0] - cx), cy + (b[1] - cy)))


def _checked_balls(level: Level, ball_states: Sequence[Sequence[float]] | None) -> list[BallState]:
    if ball_states is None:
        return [(x, y, 0.0) for x, y, _ in level.balls]
    ball_states = list(ball_states)
    if len(ball_states) != len(level.balls):
        raise UserError(f"render: {len(ball_states)} ball states for a level with {len(level.balls)} balls")
    out = []
    for k, state in enumerate(ball_states):
        values = [float(v) for v in state]
        if len(values) not in (2, 3):
            raise UserError(f"render: ball state {k} must be (x, y) or (x, y, angle), got {len(values)} numbers")
        if not all(math.isfinite(v) for v in values):
            raise UserError(f"render: ball state {k} holds a non-finite number {values}")
        out.append((values[0], values[1], values[2] if len(values) == 3 else 0.0))
    for k, (x, y, r) in enumerate(level.balls):
        if not all(math.isfinite(v) for v in (x, y, r)):
            raise UserError(f"render: ball[{k}] holds a non-finite number")
    return out


def _checked_blocks(level: Level, block_states: Sequence[Block] | None) -> list[Block]:
    blocks = (
        list(level.blocks)
        if block_states is None
        else [((float(a[0]), float(a[1])), (float(b[0]), float(b[1]))) for a, b in block_states]
    )
    if len(blocks) != level.num_blocks:
        raise UserError(f"render: {len(blocks)} block states for a level with {level.num_blocks} blocks")
    for i, (a, b) in enumerate(blocks):
        if not all(math.isfinite(v) for v in (*a, *b)):
            raise UserError(f"render: block[{i}] holds a non-finite number")
    return blocks


def render_frame(level: Level, frame: Frame | Mapping[str, Any], size: int = 600) -> Image.Image:
    """`render_level` of one rollout `Frame`, with its caption written in the top-left corner."""
    frame = Frame.coerce(frame)
    image = render_level(level, frame.balls, frame.removed, size, frame.blocks)
    if frame.caption:
        draw = ImageDraw.Draw(image)
        # A white outline keeps the caption readable over a black block.
        draw.text(
            (max(2, size // 100), max(1, size // 150)),
            frame.caption,
            fill=CAPTION_COLOUR,
            font=_font(max(8, size // 25)),
            stroke_width=max(1, size // 200),
            stroke_fill=C.BACKGROUND_COLOUR,
        )
    return image


def save_png(image: Image.Image, path: str | Path) -> Path:
    """Write `image` as PNG to `path`, creating missing parent folders; returns the path.

    The file is written to a temporary name and renamed, so a failed write leaves no half
    file and never truncates an existing picture."""
    path = Path(path)
    partial = path.with_name(path.name + ".partial")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        image.save(partial, format="PNG", optimize=True)
        partial.replace(path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            partial.unlink(missing_ok=True)
        raise UserError(f"{path}: cannot write the picture ({exc.strerror or exc})") from None
    return path


# ============================================================================ rollouts
def render_rollout_gif(
    level: Level,
    frames: Sequence[Frame | Mapping[str, Any]],
    path: str | Path,
    fps: float = 15.0,
    source_fps: float | None = None,
    size: int = 300,
) -> Path:
    """Write an animated GIF of a rollout; returns the path.

    frames: the rollout's states in time order (`Frame`s, or mappings with its keys).
    source_fps: the rate `frames` were recorded at; when it exceeds `fps`, every
      round(source_fps / fps)-th frame is kept (and always the last). None: keep all.
    fps: playback rate of the written GIF (GIF times are in 10 ms steps, so 15 fps plays as
      70 ms a frame).
    size: side of the GIF in pixels (300 halves the 600 px world, keeping the file small).
    The last frame is held for one second. Colours are I-PHYRE's exact palette (no dither).
    """
    if fps <= 0:
        raise UserError(f"gif: fps must be positive, got {fps}")
    frames = [Frame.coerce(f) for f in frames]
    if not frames:
        raise UserError("gif: a rollout needs at least one frame")
    stride = 1 if source_fps is None or source_fps <= fps else max(1, round(source_fps / fps))
    kept = frames[::stride]
    if (len(frames) - 1) % stride:
        kept.append(frames[-1])
    palette = _gif_palette()
    pictures = [render_frame(level, f, size).quantize(palette=palette, dither=Image.Dither.NONE) for f in kept]
    frame_ms = max(20, int(round(1000.0 / fps / 10.0)) * 10)
    durations = [frame_ms] * (len(pictures) - 1) + [max(frame_ms, 1000)]
    path = Path(path)
    partial = path.with_name(path.name + ".partial")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        pictures[0].save(partial, format="GIF", save_all=True, append_images=pictures[1:], duration=durations, loop=0)
        partial.replace(path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            partial.unlink(missing_ok=True)
        raise UserError(f"{path}: cannot write the GIF ({exc.strerror or exc})") from None
    return path


def frame_of_pymunk_game(game: Any, level: Level, caption: str | None = None) -> Frame:
    """The `Frame` of a running `vsfl.physics.pymunk_backend.PymunkGame` built from `level`
    (balls with their angles, blocks where they are now, eliminated blocks removed)."""
    rows = game.object_rows()
    n_blocks = level.num_blocks
    present = {slot for slot in game.slots if slot < n_blocks}
    blocks = tuple(
        ((float(rows[i][0]), float(rows[i][1])), (float(rows[i][2]), float(rows[i][3])))
        if i in present
        else level.blocks[i]
        for i in range(n_blocks)
    )
    balls = tuple((float(s[0]), float(s[1]), float(s[4])) for s in game.ball_state())
    return Frame(balls=balls, removed=frozenset(set(range(n_blocks)) - present), blocks=blocks, caption=caption)


def frame_of_env_state(state: Any, level: Level, caption: str | None = None) -> Frame:
    """The `Frame` of one (unbatched) `vsfl.game.env.EnvState` of `level`: the ball at
    ``state.physics.position`` and ``state.physics.angle``, and as removed every block of
    `level` whose ``state.physics.block_active`` slot is False. Pull one lane out of a batch
    first (``jax.tree.map(lambda x: x[i], states)``)."""
    position = np.asarray(state.physics.position, dtype=np.float64)
    angle = np.asarray(state.physics.angle, dtype=np.float64)
    active = np.asarray(state.physics.block_active, dtype=bool)
    if position.shape != (2,) or angle.shape != () or active.ndim != 1 or active.shape[0] < level.num_blocks:
        raise UserError(
            f"render: expected one unbatched env state of a level with {level.num_blocks} blocks, "
            f"got position {position.shape}, angle {angle.shape}, block_active {active.shape}"
        )
    removed = frozenset(i for i in range(level.num_blocks) if not active[i])
    return Frame(balls=((float(position[0]), float(position[1]), float(angle)),), removed=removed, caption=caption)


# ============================================================================ many levels
def contact_sheet(
    levels: Sequence[Level],
    columns: int = 4,
    titles: Sequence[str] | None = None,
    tile_size: int = 200,
    gap: int = 8,
) -> Image.Image:
    """One RGB picture of many levels: `tile_size` px tiles (each the 600 px picture reduced)
    in rows of `columns`, framed by a thin gray border, with its title (if given, cut to the
    tile's width) in a band under it."""
    if columns < 1:
        raise UserError(f"contact sheet: columns must be at least 1, got {columns}")
    if titles is not None and len(titles) != len(levels):
        raise UserError(f"contact sheet: {len(titles)} titles for {len(levels)} levels")
    count = len(levels)
    columns = max(1, min(columns, count)) if count else 1
    rows = max(1, math.ceil(count / columns))
    font = _font(max(9, tile_size // 14))
    band = (font.size + 6) if titles is not None else 0
    cell_w, cell_h = tile_size + gap, tile_size + band + gap
    sheet = Image.new("RGB", (gap + columns * cell_w, gap + rows * cell_h), SHEET_COLOUR)
    draw = ImageDraw.Draw(sheet)
    for k, level in enumerate(levels):
        x0, y0 = gap + (k % columns) * cell_w, gap + (k // columns) * cell_h
        sheet.paste(_thumbnail(level, tile_size), (x0, y0))
        draw.rectangle((x0 - 1, y0 - 1, x0 + tile_size, y0 + tile_size), outline=TILE_BORDER_COLOUR)
        if titles is not None:
            title = _fit(draw, str(titles[k]), font, tile_size)
            draw.text((x0 + tile_size / 2, y0 + tile_size + 3), title, fill=CAPTION_COLOUR, font=font, anchor="ma")
    return sheet


def _thumbnail(level: Level, size: int) -> Image.Image:
    """The 600 px picture reduced to `size` px (smoother than rasterising small)."""
    world = int(C.WORLD_SIZE)
    if size >= world:
        return render_level(level, size=size)
    return render_level(level, size=world).resize((size, size), Image.Resampling.LANCZOS)


def _fit(draw: ImageDraw.ImageDraw, text: str, font: ImageFont.FreeTypeFont | ImageFont.ImageFont, width: int) -> str:
    """`text`, cut with an ellipsis so that it is at most `width` pixels wide."""
    if draw.textlength(text, font=font) <= width:
        return text
    while text and draw.textlength(text + "…", font=font) > width:
        text = text[:-1]
    return text + "…"


def _font(pixels: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    """PIL's bundled font at `pixels` px (the bitmap default where FreeType is missing)."""
    try:
        return ImageFont.load_default(size=pixels)
    except (TypeError, OSError, ImportError):  # pragma: no cover - Pillow without FreeType
        return ImageFont.load_default()


def _gif_palette() -> Image.Image:
    """A "P" image whose palette holds the game's colours, blends of the constraint colour and
    gray levels for anti-aliased lines and text, so frames quantise without dithering."""
    colours: list[Colour] = [
        C.BACKGROUND_COLOUR,
        C.ELIMINABLE_COLOUR,
        C.FIXED_COLOUR,
        C.DYNAMIC_COLOUR,
        C.BALL_COLOUR,
        C.BALL_ANGLE_LINE_COLOUR,
        C.CONSTRAINT_COLOUR,
        CAPTION_COLOUR,
    ]
    for t in np.linspace(0.125, 0.875, 7):
        colours.append(tuple(int(round(255 + t * (c - 255))) for c in C.CONSTRAINT_COLOUR))  # type: ignore[arg-type]
        grey = int(round(255 * (1 - t)))
        colours.append((grey, grey, grey))
    flat = [v for colour in colours for v in colour]
    flat += flat[:3] * (256 - len(colours))
    palette = Image.new("P", (1, 1))
    palette.putpalette(flat)
    return palette
