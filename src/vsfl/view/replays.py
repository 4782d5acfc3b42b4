"""Replays for the level page: a click plan, or one episode of a checkpoint's policy, played on
the pymunk reference (`vsfl.game.replay`), kept for the page to fetch frame by frame as PNG
(`vsfl.game.render.render_frame`) and as a GIF download (`render_rollout_gif`).

A policy episode is played on the training env as the zero-shot evaluation plays it
(`vsfl.experiments.episodes.PolicyPlayer`; a level the batched simulator cannot run, on the
pymunk reference, as the evaluation plays it there); its actions are then replayed on pymunk,
which draws every physics frame. The two backends agree on the outcome of every plan in
`vsfl bench parity`; where they do not agree on an episode, the replay says so
(`jax_solved` != `solved`).

The store keeps the last `capacity` replays and one `PolicyPlayer` per checkpoint (the jitted
play compiles once per checkpoint and mode); JAX work runs one call at a time.
"""

from __future__ import annotations

import bisect
import collections
import dataclasses
import io
import itertools
import tempfile
import threading
from pathlib import Path
from typing import Any

from vsfl.errors import UserError
from vsfl.game.level import Level
from vsfl.game.replay import Replay, action_replay, plan_replay

SHOWN_FPS = 15
"""Frames per second of the page's animation and of the GIF (every 4th physics frame)."""
FRAME_SIZE = 300
"""Side of a frame picture in pixels (half the world, as `render_rollout_gif` draws by default)."""


@dataclasses.dataclass
class StoredReplay:
    id: str
    level: Level
    replay: Replay
    shown: list[int]
    meta: dict[str, Any]
    pictures: dict[int, bytes] = dataclasses.field(default_factory=dict)
    gif: bytes | None = None


def png_bytes(image) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return buffer.getvalue()


class ReplayStore:
    """Makes and keeps replays (see the module docstring)."""

    def __init__(self, capacity: int = 16):
        self.capacity = capacity
        self._replays: collections.OrderedDict[str, StoredReplay] = collections.OrderedDict()
        self._players: dict[str, Any] = {}
        self._ids = itertools.count()
        self._lock = threading.Lock()
        self._jax_lock = threading.Lock()

    def _keep(self, level: Level, replay: Replay, meta: dict[str, Any]) -> dict[str, Any]:
        shown = replay.kept_frames(SHOWN_FPS)

        def shown_index(frame: int) -> int:  # the first shown frame at or after the click
            return min(bisect.bisect_left(shown, frame), len(shown) - 1)

        with self._lock:
            rid = f"p{next(self._ids)}"
            meta = {"id": rid, **meta, "solved": replay.solved, "time_s": round(replay.time_s, 4),
                    "fps": SHOWN_FPS, "physics_fps": replay.fps, "frames": len(shown),
                    "times": [round(f / replay.fps, 4) for f in shown],
                    "clicks": [{**c.to_json(), "shown_frame": shown_index(c.frame)} for c in replay.clicks]}
            stored = StoredReplay(rid, level, replay, shown, meta)
            self._replays[rid] = stored
            while len(self._replays) > self.capacity:
                self._replays.popitem(last=False)
        # draw the frames in order while the page starts playing (it asks for them in order)
        threading.Thread(target=self._draw_all, args=(stored,), daemon=True).start()
        return meta

    def _draw_all(self, stored: StoredReplay) -> None:
        from vsfl.game.render import render_frame

        for k, frame in enumerate(stored.shown):
            if stored.id not in self._replays:  # dropped from the store: stop
                return
            if k not in stored.pictures:
                stored.pictures[k] = png_bytes(render_frame(stored.level, stored.replay.frames[frame], FRAME_SIZE))

    def get(self, rid: str) -> StoredReplay:
        with self._lock:
            stored = self._replays.get(rid)
        if stored is None:
            raise UserError(f"no replay {rid!r} (replays are kept for the last {self.capacity} made; play it again)")
        return stored

    # ------------------------------------------------------------------------ making
    def plan(self, level: Level, plan: Any) -> dict[str, Any]:
        """A replay of click plan `plan` (a list of [time_s, block_index])."""
        return self._keep(level, plan_replay(level, plan), {"mode": "plan", "plan": plan})

    def player(self, checkpoint_folder: Path):
        from vsfl.experiments.episodes import PolicyPlayer

        key = str(Path(checkpoint_folder).resolve())
        with self._jax_lock:
            if key not in self._players:
                self._players[key] = PolicyPlayer(checkpoint_folder)
            return self._players[key]

    def policy(self, level: Level, checkpoint_folder: Path, lane: int, greedy: bool, seed: int,
               label: dict[str, Any]) -> dict[str, Any]:
        """A replay of one episode of the policy in `checkpoint_folder` (lane `lane`)."""
        player = self.player(checkpoint_folder)
        with self._jax_lock:
            episode = player.play(level, lane=lane, greedy=greedy, seed=seed)
        replay = action_replay(level, episode.actions)
        meta = {"mode": "policy", **label, "iteration": player.iteration, "lane": lane,
                "lane_label": player.lanes[lane], "greedy": greedy, "seed": seed, "actions": episode.actions,
                "backend": episode.backend, "played_solved": episode.solved}
        if episode.backend == "jax":
            meta["jax_solved"] = episode.solved
        else:
            meta["note"] = ("the batched simulator cannot run this level: the policy played it on the pymunk "
                            "reference, as the zero-shot evaluation does")
        if episode.solved != replay.solved:
            played_on = "training env's" if episode.backend == "jax" else "pymunk"
            meta["note"] = (f"the {played_on} episode was {'solved' if episode.solved else 'not solved'}, its "
                            f"actions replayed on pymunk {'solve' if replay.solved else 'do not solve'} the level")
        return self._keep(level, replay, meta)

    # ------------------------------------------------------------------------ pictures
    def frame_png(self, rid: str, k: int) -> bytes:
        from vsfl.game.render import render_frame

        stored = self.get(rid)
        if not 0 <= k < len(stored.shown):
            raise UserError(f"replay {rid}: no frame {k} (it has frames 0..{len(stored.shown) - 1})")
        picture = stored.pictures.get(k)
        if picture is None:
            picture = png_bytes(render_frame(stored.level, stored.replay.frames[stored.shown[k]], FRAME_SIZE))
            stored.pictures[k] = picture
        return picture

    def gif_bytes(self, rid: str) -> bytes:
        from vsfl.game.render import render_rollout_gif

        stored = self.get(rid)
        if stored.gif is None:
            with tempfile.TemporaryDirectory() as folder:
                path = render_rollout_gif(stored.level, stored.replay.frames, Path(folder) / "replay.gif",
                                          fps=SHOWN_FPS, source_fps=stored.replay.fps, size=FRAME_SIZE)
                stored.gif = path.read_bytes()
        return stored.gif
