"""JSON schemas of the generator's and the evaluator's replies, for schema-constrained servers.

The generator's config is the prompt's per-block form: ``{"block": [[[[x1, y1], [x2, y2]], eli],
...], "ball": [[x, y, r]]}`` with integer pixel coordinates in the world [0, 600], eli in
{0, 1}, 1 to 11 blocks and exactly one ball. Integers (not floats) keep replies short for small
models; the schema never replaces `Level.validate()`, which still runs on every reply.

``max_text_chars`` bounds the free-text fields (think, description, evaluation) so that a small
model cannot spend its token budget on prose.
"""

from __future__ import annotations

from typing import Any

from vsfl.constants import MAX_OBJECTS, WORLD_SIZE
from vsfl.game.level import MAX_BALL_RADIUS, MIN_BALL_RADIUS

MAX_BLOCKS_IN_REPLY = MAX_OBJECTS - 1
"""The prompt says at most 11 blocks (12 objects with the ball)."""


def _coordinate() -> dict[str, Any]:
    return {"type": "integer", "minimum": 0, "maximum": int(WORLD_SIZE)}


def _fixed_array(items: list[dict[str, Any]]) -> dict[str, Any]:
    return {"type": "array", "prefixItems": items, "items": False, "minItems": len(items), "maxItems": len(items)}


FULL_RADIUS_RANGE = (int(MIN_BALL_RADIUS), int(MAX_BALL_RADIUS))
"""Every radius `Level.validate()` accepts."""


def level_schema(radius_range: tuple[int, int] = FULL_RADIUS_RANGE, min_blocks: int = 1) -> dict[str, Any]:
    """The per-block config form as a JSON schema; the ball's radius in `radius_range` (px),
    `min_blocks` to 11 blocks."""
    point = _fixed_array([_coordinate(), _coordinate()])
    block = _fixed_array([_fixed_array([point, point]), {"type": "integer", "enum": [0, 1]}])
    radius = {"type": "integer", "minimum": int(radius_range[0]), "maximum": int(radius_range[1])}
    ball = _fixed_array([_coordinate(), _coordinate(), radius])
    return {
        "type": "object",
        "properties": {
            "block": {"type": "array", "items": block, "minItems": int(min_blocks), "maxItems": MAX_BLOCKS_IN_REPLY},
            "ball": {"type": "array", "items": ball, "minItems": 1, "maxItems": 1},
        },
        "required": ["block", "ball"],
        "additionalProperties": False,
    }


def _text(max_chars: int | None) -> dict[str, Any]:
    schema: dict[str, Any] = {"type": "string"}
    if max_chars is not None:
        schema["maxLength"] = max_chars
    return schema


def generator_reply_schema(
    think: bool,
    max_text_chars: int | None = None,
    radius_range: tuple[int, int] = FULL_RADIUS_RANGE,
    min_blocks: int = 1,
) -> dict[str, Any]:
    """``{"think"?, "description", "new_game_config"}`` in that order (order matters to
    grammar-constrained decoders: the model thinks before it writes the config)."""
    properties: dict[str, Any] = {}
    if think:
        properties["think"] = _text(max_text_chars)
    properties["description"] = _text(max_text_chars)
    properties["new_game_config"] = level_schema(radius_range, min_blocks)
    return {"type": "object", "properties": properties, "required": list(properties), "additionalProperties": False}


def evaluator_reply_schema(max_text_chars: int | None = None) -> dict[str, Any]:
    """``{"think", "evaluation", "score"}`` with an integer score in [1, 100]."""
    properties = {
        "think": _text(max_text_chars),
        "evaluation": _text(max_text_chars),
        "score": {"type": "integer", "minimum": 1, "maximum": 100},
    }
    return {"type": "object", "properties": properties, "required": list(properties), "additionalProperties": False}
