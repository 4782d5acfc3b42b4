"""The headless renderer: the template against the reference renderer's picture, colours of
each object type at known pixels, states, GIFs, contact sheets, and (where pygame and iphyre
are installed) pixel equality with pymunk's own pygame drawing on all 40 I-PHYRE games."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from vsfl import constants as C
from vsfl.errors import UserError
from vsfl.game.builtin import template
from vsfl.game.level import Level
from vsfl.game.render import (
    Frame,
    contact_sheet,
    frame_of_pymunk_game,
    render_frame,
    render_level,
    render_rollout_gif,
    save_png,
)
from vsfl.physics.pymunk_backend import PymunkGame

REFERENCE_PNG = Path(__file__).parent / "data" / "hole_hard_reference.png"
WHITE, GRAY, BLACK, BLUE, RED = (
    C.BACKGROUND_COLOUR,
    C.ELIMINABLE_COLOUR,
    C.FIXED_COLOUR,
    C.DYNAMIC_COLOUR,
    C.BALL_COLOUR,
)
ANGLE_LINE, PURPLE = C.BALL_ANGLE_LINE_COLOUR, C.CONSTRAINT_COLOUR
SHEET_BACKGROUND = (236, 236, 236)


def pixels(image: Image.Image) -> np.ndarray:
    return np.asarray(image.convert("RGB"), dtype=np.int16)


def at(image: Image.Image, x: int, y: int) -> tuple[int, int, int]:
    return tuple(int(v) for v in image.convert("RGB").getpixel((x, y)))


def one_block_level(block, dynamic=0, eli=0, ball=(300.0, 100.0, 20.0), joints=(), springs=()) -> Level:
    return Level(blocks=(block,), balls=(ball,), eli=(eli, 0), dynamic=(dynamic, 1), joints=joints, springs=springs)


# ----------------------------------------------------------------------------- the reference
def test_template_matches_the_reference_picture():
    mine = pixels(render_level(template()))
    reference = pixels(Image.open(REFERENCE_PNG))
    assert mine.shape == reference.shape == (600, 600, 3)
    mean_abs = np.abs(mine - reference).mean()
    differing = int(np.any(mine != reference, axis=-1).sum())
    assert mean_abs < 0.01 and differing <= 10, f"mean |diff| {mean_abs:.4f}, {differing} pixels differ"
    # In fact the rasteriser is pygame's, so the pictures are identical.
    assert differing == 0


def test_template_uses_exactly_the_reference_colours():
    def colour_counts(image: Image.Image) -> dict[tuple[int, int, int], int]:
        return {(r, g, b): n for n, (r, g, b) in image.convert("RGB").getcolors(maxcolors=1 << 16)}

    mine, reference = colour_counts(render_level(template())), colour_counts(Image.open(REFERENCE_PNG))
    # no anti-aliasing: every pixel is one of these five, in the same amounts
    assert set(mine) == set(reference) == {WHITE, GRAY, BLACK, RED, ANGLE_LINE}
    assert mine == reference
    assert mine[WHITE] > 0.9 * 600 * 600 and mine[BLACK] > mine[GRAY] > mine[RED] > mine[ANGLE_LINE] == 21


def test_template_colours_at_known_pixels():
    image = render_level(template())
    assert at(image, 300, 550) == WHITE  # empty floor of the world
    assert at(image, 115, 112) == RED  # the ball, above its angle line
    assert at(image, 130, 120) == ANGLE_LINE  # angle 0: the line runs right from the centre
    assert at(image, 120, 130) == RED  # ... and not down
    assert at(image, 215, 175) == GRAY  # middle of the eliminable ramp
    assert at(image, 160, 115) == GRAY  # the eliminable stopper
    assert at(image, 175, 400) == BLACK  # the fixed left floor


def test_capsule_geometry_of_a_horizontal_block():
    """Block (100, 400)-(250, 400), radius 10, by pygame's rules: the thick line covers rows
    391..410, the quadrilateral 390..410, the end discs x0-10..x0+9 and y0-10..y0+9."""
    image = render_level(template())
    column = [at(image, 175, y) for y in range(385, 416)]
    black_rows = [385 + k for k, c in enumerate(column) if c == BLACK]
    assert black_rows == list(range(390, 411))
    row = [at(image, x, 400) for x in range(85, 265)]
    black_columns = [85 + k for k, c in enumerate(row) if c == BLACK]
    assert black_columns[0] == 90 and black_columns[-1] == 259  # round caps reach r = 10 out
    assert at(image, 91, 391) == WHITE  # the corner outside the left cap is empty


def test_dynamic_block_is_blue_and_drawn_under_static_ones():
    level = Level(
        blocks=(((100.0, 300.0), (300.0, 300.0)), ((200.0, 250.0), (200.0, 350.0))),
        balls=((500.0, 100.0, 15.0),),
        eli=(0, 0, 0),
        dynamic=(1, 0, 1),
    )
    image = render_level(level)
    assert at(image, 150, 300) == BLUE
    assert at(image, 200, 300) == BLACK  # the crossing static block is drawn on top (pymunk's order)
    assert at(image, 200, 260) == BLACK


def test_joint_is_purple_between_object_centres():
    level = one_block_level(((100.0, 200.0), (200.0, 200.0)), ball=(400.0, 200.0, 20.0), joints=((0, 1),))
    image = render_level(level)
    assert at(image, 150, 200) == PURPLE  # anchor dot at the block's centre (on top of the block)
    assert at(image, 400, 197) == PURPLE  # anchor dot at the ball's centre, above its angle line
    # a horizontal joint on whole pixels is one full-strength purple row
    assert all(at(image, x, 200) == PURPLE for x in range(160, 380))
    assert at(image, 300, 199) == WHITE and at(image, 300, 201) == WHITE


def test_spring_is_a_purple_zigzag():
    level = one_block_level(((100.0, 200.0), (200.0, 200.0)), ball=(400.0, 200.0, 20.0), springs=((0, 1),))
    image = pixels(render_level(level))
    band = image[185:216, 200:378]
    touched = np.any(band != 255, axis=-1)
    rows = np.nonzero(touched.any(axis=1))[0]
    assert rows.min() + 185 <= 195 and rows.max() + 185 >= 205  # teeth 6 px each side of y = 200
    coloured = band[touched]
    # blends of purple on white only: the green channel falls at least as much as red and blue
    assert np.all(coloured[:, 1] <= coloured[:, 0]) and np.all(coloured[:, 1] <= coloured[:, 2])


# ----------------------------------------------------------------------------- states
def test_removed_blocks_and_their_constraints_are_not_drawn():
    level = one_block_level(((100.0, 200.0), (200.0, 200.0)), eli=1, ball=(400.0, 200.0, 20.0), joints=((0, 1),))
    image = render_level(level, removed={0})
    assert at(image, 120, 200) == WHITE
    assert at(image, 300, 200) == WHITE  # the joint went with the block
    assert at(image, 390, 195) == RED


def test_ball_states_override_the_configuration():
    level = template()
    image = render_level(level, ball_states=[(300.0, 500.0, math.pi / 2)])
    assert at(image, 112, 112) == WHITE  # the start position is empty
    assert at(image, 300, 510) == ANGLE_LINE  # angle pi/2 (y down): the line points down
    assert at(image, 310, 500) == RED
    assert at(image, 290, 500) == RED
    two_numbers = render_level(level, ball_states=[(300.0, 500.0)])
    assert at(two_numbers, 310, 500) == ANGLE_LINE  # (x, y) means angle 0


def test_block_states_move_blocks():
    level = template()
    moved = list(level.blocks)
    moved[2] = ((100.0, 500.0), (250.0, 500.0))
    image = render_level(level, block_states=moved)
    assert at(image, 175, 400) == WHITE and at(image, 175, 500) == BLACK


def test_a_ball_leaving_the_picture_is_clipped():
    image = render_level(template(), ball_states=[(300.0, 605.0, 1.0)])
    assert at(image, 300, 599) in (RED, ANGLE_LINE)
    render_level(template(), ball_states=[(-1e6, 1e9, 0.3)])  # far away: nothing to draw, no error


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"ball_states": [(1.0, 2.0, 0.0), (3.0, 4.0, 0.0)]}, "2 ball states for a level with 1 balls"),
        ({"ball_states": [(float("nan"), 2.0, 0.0)]}, "non-finite"),
        ({"ball_states": [(1.0,)]}, "(x, y) or (x, y, angle)"),
        ({"removed": [8]}, "removed block 8 does not exist"),
        ({"block_states": [((0.0, 0.0), (1.0, 1.0))]}, "1 block states for a level with 8 blocks"),
        ({"size": 0}, "size must be a positive"),
    ],
)
def test_bad_states_are_user_errors(kwargs, message):
    with pytest.raises(UserError, match=message.replace("(", r"\(").replace(")", r"\)")):
        render_level(template(), **kwargs)


def test_size_scales_the_world():
    for size in (1, 37, 300, 900):
        assert render_level(template(), size=size).size == (size, size)
    half = render_level(template(), size=300)
    assert at(half, 60, 56) == RED and at(half, 108, 88) == GRAY and at(half, 88, 200) == BLACK
    double = render_level(template(), size=1200)
    assert at(double, 350, 800) == BLACK and at(double, 350, 825) == WHITE  # floor: rows 780..821


# ----------------------------------------------------------------------------- frames and GIFs
def test_frame_coercion():
    assert Frame.coerce({"balls": [[1, 2, 3]], "removed": [1], "caption": "x"}) == Frame(
        balls=((1, 2, 3),), removed=frozenset({1}), caption="x"
    )
    assert Frame.coerce(([(1, 2, 3)], [0])) == Frame(balls=((1, 2, 3),), removed=frozenset({0}))
    with pytest.raises(ValueError, match="unknown key 'ball'"):
        Frame.coerce({"ball": []})


def test_caption_is_written_in_the_corner():
    level = template()
    plain = pixels(render_frame(level, Frame()))
    captioned = pixels(render_frame(level, Frame(caption="t = 1.0 s  solved")))
    changed = np.any(plain != captioned, axis=-1)
    ys, xs = np.nonzero(changed)
    assert changed.sum() > 50 and ys.max() < 40 and xs.max() < 300


def template_solution_frames() -> tuple[list[Frame], PymunkGame]:
    """The template with the stopper clicked at 1 s and the ramp at 3.4 s, 60 fps, 8 s."""
    level = template()
    game = PymunkGame(level.blocks, level.balls, level.eli, level.dynamic)
    stopper, ramp = level.block_centre(1), level.block_centre(0)
    frames = []
    for frame in range(8 * 60):
        frames.append(frame_of_pymunk_game(game, level, caption=f"t = {game.time_s:.2f} s"))
        click = stopper if frame == 60 else ramp if frame == 204 else None
        game.step(click)
    return frames, game


def test_frames_of_a_pymunk_rollout_follow_the_game():
    frames, game = template_solution_frames()
    assert frames[0].removed == frozenset() and frames[0].balls == ((120.0, 120.0, 0.0),)
    assert frames[61].removed == frozenset({1}) and frames[-1].removed == frozenset({0, 1})
    assert game.solved()
    image = render_frame(template(), frames[100])
    assert at(image, 160, 115) == WHITE  # the stopper is gone
    x, y, _ = frames[100].balls[0]
    assert at(image, round(x), round(y) - 10) == RED


def test_rollout_gif(tmp_path):
    frames, _ = template_solution_frames()
    path = render_rollout_gif(template(), frames, tmp_path / "gifs" / "rollout.gif", fps=15, source_fps=60)
    assert path.exists() and not (tmp_path / "gifs" / "rollout.gif.partial").exists()
    with Image.open(path) as gif:
        assert gif.size == (300, 300)
        assert gif.n_frames == 121  # 480 frames: every 4th (0..476), then the last (479)
        durations = []
        for k in range(gif.n_frames):
            gif.seek(k)
            durations.append(gif.info["duration"])
        gif.seek(0)
        first = pixels(gif)
    assert durations[0] == 70 and durations[-1] == 1000
    expected = pixels(render_frame(template(), frames[0], 300))
    # The palette holds every colour of the scene exactly; the caption's anti-aliased text is
    # quantised to the nearest of its gray levels.
    assert np.array_equal(first[30:], expected[30:])
    assert np.abs(first[:30] - expected[:30]).max() <= 24
    assert path.stat().st_size < 200_000


def test_gif_keeps_the_last_frame_and_checks_its_input(tmp_path):
    frames = [Frame(balls=((120.0, 120.0 + 10 * k, 0.0),)) for k in range(11)]
    path = render_rollout_gif(template(), frames, tmp_path / "a.gif", fps=10, source_fps=30, size=60)
    with Image.open(path) as gif:
        assert gif.n_frames == 5  # every 3rd (0, 3, 6, 9), then the last one (10)
        gif.seek(4)
        assert at(gif, 12, 20) == RED  # frame 10: the ball's centre at (120, 220) / 10
    path = render_rollout_gif(template(), frames[:10], tmp_path / "a.gif", fps=10, source_fps=30, size=60)
    with Image.open(path) as gif:
        assert gif.n_frames == 4  # 0, 3, 6, 9: the last one is already in
    with pytest.raises(UserError, match="at least one frame"):
        render_rollout_gif(template(), [], tmp_path / "b.gif")
    with pytest.raises(UserError, match="fps must be positive"):
        render_rollout_gif(template(), frames, tmp_path / "c.gif", fps=0)


def test_frames_of_jax_env_states():
    jax = pytest.importorskip("jax")
    from vsfl.game import env
    from vsfl.game.level_arrays import from_level
    from vsfl.game.render import frame_of_env_state

    level = template()
    params = env.EnvParams()
    _, state = env.reset_to_level(jax.random.PRNGKey(0), from_level(level), params)
    start = frame_of_env_state(state, level, caption="start")
    assert start.balls == ((120.0, 120.0, 0.0),) and start.removed == frozenset() and start.caption == "start"
    _, state, *_ = env.step(jax.random.PRNGKey(1), state, np.int32(2), params)  # action 2 clicks block 1
    after = frame_of_env_state(state, level)
    assert after.removed == frozenset({1})
    x, y = (float(v) for v in np.asarray(state.physics.position))
    assert after.balls[0][:2] == (x, y)
    assert at(render_frame(level, after), 160, 115) == WHITE  # the stopper is gone from the picture
    batched = jax.tree.map(lambda leaf: np.stack([leaf, leaf]), state)
    with pytest.raises(UserError, match="one unbatched env state"):
        frame_of_env_state(batched, level)


# ----------------------------------------------------------------------------- sheets and files
def test_contact_sheet_layout_and_tiles():
    levels = [template(), template().replace(eli=(0,) * 9)] * 2 + [template()]
    sheet = contact_sheet(levels, columns=3, titles=[f"level {k}" for k in range(5)], tile_size=100, gap=8)
    assert sheet.width == 8 + 3 * (100 + 8)
    band = (sheet.height - 8) // 2 - 100 - 8
    assert 9 <= band <= 30
    for k, level in enumerate(levels):
        x0, y0 = 8 + (k % 3) * 108, 8 + (k // 3) * (108 + band)
        tile = pixels(sheet.crop((x0, y0, x0 + 100, y0 + 100)))
        expected = pixels(render_level(level).resize((100, 100), Image.Resampling.LANCZOS))
        assert np.array_equal(tile, expected), k
        title = pixels(sheet.crop((x0, y0 + 101, x0 + 100, y0 + 100 + band)))
        assert (title < 100).any()  # dark title text under the tile
    empty_cell = pixels(sheet.crop((8 + 2 * 108, 8 + 108 + band, 8 + 2 * 108 + 100, 8 + 108 + band + 100)))
    assert np.all(empty_cell == SHEET_BACKGROUND)
    untitled = contact_sheet(levels, columns=5, tile_size=50)
    assert untitled.size == (8 + 5 * 58, 8 + 58)


def test_contact_sheet_errors():
    with pytest.raises(UserError, match="2 titles for 1 levels"):
        contact_sheet([template()], titles=["a", "b"])
    with pytest.raises(UserError, match="columns must be at least 1"):
        contact_sheet([template()], columns=0)
    assert contact_sheet([]).size[0] > 0


def test_save_png_round_trips_and_reports_bad_paths(tmp_path):
    image = render_level(template(), size=64)
    path = save_png(image, tmp_path / "new" / "dir" / "t.png")
    assert np.array_equal(pixels(Image.open(path)), pixels(image))
    assert [p.name for p in path.parent.iterdir()] == ["t.png"]
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(UserError, match="cannot write the picture"):
        save_png(image, blocker / "t.png")
    with pytest.raises(UserError, match="cannot write the picture"):
        save_png(image, tmp_path)  # a folder, not a file name
    assert not list(tmp_path.glob("*.partial"))


# ----------------------------------------------------------------------------- pygame oracle
def pygame_picture(game: PymunkGame, level: Level) -> np.ndarray:
    """What I-PHYRE shows: pymunk's pygame debug drawing with I-PHYRE's shape colours, minus
    pymunk's contact-point marks (solver state that a `Frame` does not carry)."""
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    import pygame
    import pymunk.pygame_util

    for body, slot in zip(game.space.bodies, game.slots, strict=True):
        for shape in body.shapes:
            if slot >= level.num_blocks:
                shape.color = (*RED, 255)
            elif not level.dynamic[slot]:
                shape.color = (*(GRAY if level.eli[slot] else BLACK), 255)
    surface = pygame.Surface((600, 600))
    surface.fill(WHITE)
    options = pymunk.pygame_util.DrawOptions(surface)
    options.flags = options.DRAW_SHAPES | options.DRAW_CONSTRAINTS
    game.space.debug_draw(options)
    return np.transpose(pygame.surfarray.array3d(surface), (1, 0, 2)).astype(np.int16)


def test_pixel_identical_to_pymunk_pygame_drawing_on_the_iphyre_games():
    pytest.importorskip("pygame")
    pytest.importorskip("iphyre")
    from vsfl.game.builtin import iphyre_games

    mismatches = {}
    for name, level in iphyre_games().items():
        game = PymunkGame(level.blocks, level.balls, level.eli, level.dynamic, level.joints, level.springs)
        first_eliminable = game.action_points()[1]
        for frame in range(181):
            if frame in (0, 90, 180):  # start, after a click at 0.5 s, 3 s in
                mine = pixels(render_frame(level, frame_of_pymunk_game(game, level)))
                differing = int(np.any(mine != pygame_picture(game, level), axis=-1).sum())
                if differing:
                    mismatches[(name, frame)] = differing
            game.step(first_eliminable if frame == 30 else None)
    assert not mismatches
