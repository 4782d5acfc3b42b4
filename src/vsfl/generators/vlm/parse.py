"""Reading model replies: the generator's level and the evaluator's score.

Generator replies come in two forms, both accepted whatever the request asked for:

- tags (thesis Appendix A): ``<think>..</think> <description>..</description>
  <new_game_config>..</new_game_config>``; the config may sit in a code fence, may carry
  trailing commas, and may be in either block format (the prompt's per-block form or I-PHYRE's
  ``block``/``ball``/``eli``/``dynamic`` form); a missing closing tag of the config is tolerated;
- JSON (schema-constrained servers): ``{"think": .., "description": .., "new_game_config":
  {..}}`` (the config may also be a JSON string), possibly fenced.

Every reply gives a `GenerationParse`: a valid `Level`, or a rejection `reason` (one of
`REJECTION_REASONS`) with a one-line `detail`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from typing import Any

from vsfl.game import jsonfile
from vsfl.game.jsonfile import JsonInputError
from vsfl.game.level import Level, LevelFormatError

REJECTION_REASONS = {
    "empty_reply": "the reply has no text",
    "no_config": "no <new_game_config> part and no JSON config in the reply",
    "json_syntax": "the config is not valid JSON",
    "level_format": "the JSON cannot be read as a level (wrong structure or types)",
    "invalid_level": "the level fails validation (out of the world, too many objects, ...)",
    "duplicate": "the same scene (canonical hash) is already in the pool",
    "copy_of_example": "the level is the in-context example itself",
    "request_failed": "the request failed after all retries",
}
"""Every reason a generation attempt can be rejected for, with what it means."""

_FENCE = re.compile(r"```[A-Za-z0-9_-]*[ \t]*\n?(.*?)```", re.DOTALL)
_TRAILING_COMMA = re.compile(r",(\s*[\]}])")


@dataclasses.dataclass(frozen=True)
class GenerationParse:
    """What a generator reply says: think/description text (None when absent), and either a
    valid `level` or a rejection `reason` + `detail`."""

    think: str | None
    description: str | None
    level: Level | None
    reason: str | None = None
    detail: str | None = None

    @property
    def accepted(self) -> bool:
        return self.level is not None


@dataclasses.dataclass(frozen=True)
class ScoreParse:
    """An evaluator reply: the integer score in [1, 100], or a rejection reason + detail."""

    score: int | None
    think: str | None = None
    evaluation: str | None = None
    reason: str | None = None
    detail: str | None = None


def tag_content(text: str, tag: str, *, allow_unclosed: bool = False) -> str | None:
    """The text inside the first ``<tag>...</tag>`` (case-insensitive), stripped; None if absent.

    allow_unclosed: with no closing tag, take everything after the opening tag.
    """
    match = re.search(rf"<{tag}\s*>(.*?)</{tag}\s*>", text, re.DOTALL | re.IGNORECASE)
    if match:
        return match.group(1).strip()
    if allow_unclosed:
        match = re.search(rf"<{tag}\s*>(.*)\Z", text, re.DOTALL | re.IGNORECASE)
        if match:
            return match.group(1).strip()
    return None


def strip_code_fence(text: str) -> str:
    """The body of the first fenced block in `text`, else `text` stripped (an unclosed opening
    fence is dropped too)."""
    match = _FENCE.search(text)
    if match:
        return match.group(1).strip()
    stripped = text.strip()
    if stripped.startswith("```"):
        stripped = stripped.split("\n", 1)[1] if "\n" in stripped else ""
    return stripped.strip()


def loads_lenient(text: str) -> Any:
    """`vsfl.game.jsonfile.parse` (bounded nesting, finite numbers) after removing code fences
    and trailing commas (the thesis' own sample config has them). Raises `JsonInputError`."""
    body = strip_code_fence(text)
    try:
        return jsonfile.parse(body)
    except JsonInputError as exc:
        if exc.field != "json":
            raise
        return jsonfile.parse(_TRAILING_COMMA.sub(r"\1", body))


def _first_json_object(text: str) -> str | None:
    """The text from the first '{' to the last '}' (a JSON reply wrapped in prose)."""
    start, end = text.find("{"), text.rfind("}")
    if start == -1 or end <= start:
        return None
    return text[start : end + 1]


def _json_error(exc: JsonInputError) -> str:
    return exc.problem if exc.field == "json" else str(exc)


def _json_reason(exc: JsonInputError) -> str:
    """json_syntax for text that is not JSON (or nested too deeply), level_format for a
    number vsfl refuses (out of range, NaN, Infinity)."""
    return "json_syntax" if exc.field == "json" else "level_format"


def level_from_config(config: Any) -> tuple[Level | None, str | None, str | None]:
    """(level, None, None) when `config` is a valid level, else (None, reason, detail)."""
    if isinstance(config, str):
        try:
            config = loads_lenient(config)
        except JsonInputError as exc:
            return None, _json_reason(exc), _json_error(exc)
    try:
        level = Level.from_dict(config)
    except LevelFormatError as exc:
        return None, "level_format", str(exc)
    problems = level.validate()
    if problems:
        return None, "invalid_level", "; ".join(str(p) for p in problems)
    return level, None, None


def parse_generation_reply(text: str | None) -> GenerationParse:
    """Read a generator reply (either form, see the module docstring)."""
    if text is None or not text.strip():
        return GenerationParse(None, None, None, "empty_reply", "the model returned no text")
    config_text = tag_content(text, "new_game_config", allow_unclosed=True)
    think = tag_content(text, "think")
    description = tag_content(text, "description")
    if config_text is not None:
        if not config_text:
            return GenerationParse(think, description, None, "json_syntax", "the <new_game_config> part is empty")
        try:
            config = loads_lenient(config_text)
        except JsonInputError as exc:
            return GenerationParse(think, description, None, _json_reason(exc), _json_error(exc))
        level, reason, detail = level_from_config(config)
        return GenerationParse(think, description, level, reason, detail)
    # No tags: the JSON (schema) form, or a bare config.
    candidate = strip_code_fence(text)
    try:
        data = loads_lenient(candidate)
    except JsonInputError as exc:
        if exc.field != "json":  # JSON, but holding a number vsfl refuses
            return GenerationParse(think, description, None, _json_reason(exc), _json_error(exc))
        inner = _first_json_object(candidate)
        if inner is None:
            return GenerationParse(think, description, None, "no_config", "no <new_game_config> part and no JSON")
        try:
            data = loads_lenient(inner)
        except JsonInputError as inner_exc:
            shown = exc if inner_exc.field == "json" else inner_exc
            return GenerationParse(think, description, None, _json_reason(shown), _json_error(shown))
    if not isinstance(data, dict):
        return GenerationParse(think, description, None, "no_config", f"the JSON reply is a {type(data).__name__}")
    if "new_game_config" in data:
        think = _text_field(data.get("think"))
        description = _text_field(data.get("description"))
        level, reason, detail = level_from_config(data["new_game_config"])
        return GenerationParse(think, description, level, reason, detail)
    if "block" in data or "ball" in data:
        level, reason, detail = level_from_config(data)
        return GenerationParse(think, description, level, reason, detail)
    keys = ", ".join(sorted(map(str, data))[:5]) or "none"
    return GenerationParse(
        think, description, None, "no_config", f"the JSON reply has no new_game_config (keys: {keys})"
    )


def _text_field(value: Any) -> str | None:
    if value is None:
        return None
    return value if isinstance(value, str) else json.dumps(value)


_NUMBER = re.compile(r"-?\d+(?:\.\d+)?")


def _score_value(value: Any) -> tuple[int | None, str | None]:
    if isinstance(value, bool):
        return None, f"score {value!r} is not a number"
    if isinstance(value, (int, float)):
        try:
            number = float(value)
        except OverflowError:
            return None, "score is out of range"
    else:
        match = _NUMBER.search(str(value))
        if not match:
            return None, f"no number in the score {str(value)[:40]!r}"
        number = float(match.group(0))
    if not math.isfinite(number):
        return None, "score is out of range"
    if not number.is_integer():
        number = round(number)
    if not 1 <= number <= 100:
        return None, f"score {number:g} is outside [1, 100]"
    return int(number), None


def parse_score_reply(text: str | None) -> ScoreParse:
    """Read an evaluator reply: ``<score>N</score>`` (tags) or ``{"score": N, ...}`` (JSON).

    The first number inside the score part counts ("87/100" gives 87); it must lie in [1, 100].
    """
    if text is None or not text.strip():
        return ScoreParse(None, reason="empty_reply", detail="the model returned no text")
    score_text = tag_content(text, "score")
    if score_text is not None:
        score, problem = _score_value(score_text)
        think, evaluation = tag_content(text, "think"), tag_content(text, "evaluation")
        if problem:
            return ScoreParse(None, think, evaluation, "bad_score", problem)
        return ScoreParse(score, think, evaluation)
    try:
        data = loads_lenient(text)
    except JsonInputError:
        inner = _first_json_object(text)
        data = None
        if inner is not None:
            try:
                data = loads_lenient(inner)
            except JsonInputError:
                data = None
    if not isinstance(data, dict) or "score" not in data:
        return ScoreParse(None, reason="no_score", detail="no <score> part and no JSON score in the reply")
    score, problem = _score_value(data["score"])
    think, evaluation = _text_field(data.get("think")), _text_field(data.get("evaluation"))
    if problem:
        return ScoreParse(None, think, evaluation, "bad_score", problem)
    return ScoreParse(score, think, evaluation)
