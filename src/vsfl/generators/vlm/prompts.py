"""Prompt templates of the VLM generator and evaluator, read from ``vsfl/data/prompts``.

The bodies (``generator.txt``, ``evaluator.txt``) are the thesis' Appendix A prompts; the
variants and the pieces that fill their ``${...}`` holes live in ``variants.toml``. A prompt is
built for one in-context example level (any level whose blocks are static and that has one
ball) and for one reply format: tags (the thesis' free-text form) or JSON (when the server
constrains the reply to a schema).

Images: a visual variant attaches the example's picture only when the caller says the model can
see (`vision=True`). For a text-only model the picture is dropped and a note saying so is
returned with the messages, so that the record of the attempt tells the truth.
"""

from __future__ import annotations

import base64
import dataclasses
import io
import json
import string
import tomllib
from functools import cache
from importlib import resources
from typing import Any

from vsfl.errors import UserError
from vsfl.game.level import Level

PROMPTS_PACKAGE_DIR = "data/prompts"


@dataclasses.dataclass(frozen=True)
class Variant:
    """One prompt variant of the generator.

    name: its key in variants.toml (e.g. ``variation-visual-think``); goal: the goal sentence;
    example: whether the in-context example is shown; visual: whether its picture is attached
    (to a seeing model only); think: whether a ``<think>`` part is asked for; learnable_examples:
    the variant takes several examples with the current agent's success rate on each (online
    re-grounding, `build_online_prompt`) instead of one.
    """

    name: str
    summary: str
    goal: str
    example: bool
    visual: bool
    think: bool
    learnable_examples: bool = False


@dataclasses.dataclass(frozen=True)
class Prompt:
    """Chat messages ready for the OpenAI API, plus what was done to build them.

    messages: ``[{"role": "user", "content": str | list of parts}]``; images_sent: how many
    images are in the messages; notes: human-readable facts for the record (e.g. a dropped
    picture).
    """

    messages: list[dict[str, Any]]
    images_sent: int
    notes: tuple[str, ...] = ()

    @property
    def text(self) -> str:
        """The prompt's text (image parts left out)."""
        content = self.messages[0]["content"]
        if isinstance(content, str):
            return content
        return "".join(part["text"] for part in content if part["type"] == "text")


@cache
def _read(name: str) -> str:
    return resources.files("vsfl").joinpath(f"{PROMPTS_PACKAGE_DIR}/{name}").read_text(encoding="utf-8")


@cache
def _config() -> dict[str, Any]:
    return tomllib.loads(_read("variants.toml"))


def variants() -> dict[str, Variant]:
    """Every generator variant, by name, in the file's order."""
    config = _config()
    pieces = config["pieces"]
    out = {}
    for name, spec in config["variants"].items():
        out[name] = Variant(
            name=name,
            summary=spec["summary"],
            goal=pieces[spec["goal"]],
            example=bool(spec["example"]),
            visual=bool(spec["visual"]),
            think=bool(spec["think"]),
            learnable_examples=spec.get("examples", "one") == "learnable",
        )
    return out


def get_variant(name: str) -> Variant:
    """The variant called `name`; an unknown name raises a one-line `UserError` listing them."""
    table = variants()
    if name not in table:
        raise UserError(f"unknown prompt variant {name!r}; choose one of: {', '.join(table)}")
    return table[name]


def _compact_number(value: float) -> int | float:
    return int(value) if float(value).is_integer() else value


def level_prompt_json(level: Level) -> str:
    """`level` in the prompt's per-block form, one block per line, whole numbers without ``.0``::

        {
          "block": [
            [[[100,150],[330,200]],1],
            ...
          ],
          "ball": [[120,120,20]]
        }

    (compact inside a block: the form schema-constrained replies are written in, so a small
    model sees the example in the form it must write). Raises `UserError` when the level has
    what that form cannot say (dynamic blocks, joints, springs, or other than one ball): the
    prompt tells the model that only the ball moves.
    """
    problems = []
    if len(level.balls) != 1:
        problems.append(f"{len(level.balls)} balls")
    if any(level.dynamic[: level.num_blocks]):
        problems.append("dynamic blocks")
    if level.joints or level.springs:
        problems.append("joints or springs")
    if problems:
        raise UserError(
            "the prompt's config format has one ball and static blocks only; this level has " + ", ".join(problems)
        )
    compact = {"separators": (",", ":")}
    block_lines = ",\n".join(
        "    "
        + json.dumps([[[_compact_number(v) for v in a], [_compact_number(v) for v in b]], level.eli[i]], **compact)
        for i, (a, b) in enumerate(level.blocks)
    )
    ball = json.dumps([[_compact_number(v) for v in ball] for ball in level.balls], **compact)
    return '{\n  "block": [\n' + block_lines + '\n  ],\n  "ball": ' + ball + "\n}"


def image_data_url(image: Any) -> str:
    """A PIL image as a ``data:image/png;base64,...`` URL (the form the OpenAI API takes)."""
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


def render_example(level: Level) -> Any:
    """The example's picture via `vsfl.game.render.render_level`; a clear error if unavailable."""
    try:
        from vsfl.game.render import render_level
    except ImportError as exc:
        raise UserError(f"a visual prompt needs vsfl.game.render.render_level, which is unavailable ({exc})") from None
    return render_level(level)


def _user_message(text: str, image_url: str | None) -> list[dict[str, Any]]:
    if image_url is None:
        return [{"role": "user", "content": text}]
    return [
        {
            "role": "user",
            "content": [
                {"type": "text", "text": text},
                {"type": "image_url", "image_url": {"url": image_url}},
            ],
        }
    ]


def _substitute(template: str, **values: str) -> str:
    return string.Template(template).substitute(**values)


def build_generator_prompt(
    variant: Variant | str,
    example: Level,
    *,
    example_name: str = "hole_hard",
    vision: bool,
    json_reply: bool,
    example_image: Any | None = None,
) -> Prompt:
    """The generator's chat messages for `variant` with `example` as the in-context example.

    vision: whether the model can see; a visual variant attaches `example_image` (rendered
    from `example` when None) only then. json_reply: ask for the JSON form (schema-constrained
    servers) instead of the thesis' tags.
    """
    if isinstance(variant, str):
        variant = get_variant(variant)
    if variant.learnable_examples:
        raise UserError(f"variant {variant.name} takes the current policy's learnable levels as examples: "
                        "it is for online re-grounding (vsfl train --online), not vsfl generate")
    pieces = _config()["pieces"]
    notes: list[str] = []
    attach = variant.visual and variant.example and vision
    if variant.visual and not vision:
        notes.append(f"variant {variant.name} is visual but the model is declared text-only: no image sent")
    example_section = ""
    if variant.example:
        example_section = _substitute(
            pieces["example_section"], example_name=example_name, example_json=level_prompt_json(example)
        )
        if attach:
            example_section += pieces["image_note"]
    if json_reply:
        format_section = pieces["format_json_think" if variant.think else "format_json"]
    else:
        format_section = pieces["format_tags_think" if variant.think else "format_tags"]
    text = _substitute(
        _read("generator.txt"), goal=variant.goal, example_section=example_section, format_section=format_section
    ).rstrip("\n")
    image_url = None
    if attach:
        image_url = image_data_url(example_image if example_image is not None else render_example(example))
    return Prompt(_user_message(text, image_url), images_sent=int(image_url is not None), notes=tuple(notes))


@dataclasses.dataclass(frozen=True)
class LearnableExample:
    """One in-context example of an online prompt: a level, its name in the prompt and the
    current agent's success rate on it (in [0, 1])."""

    name: str
    level: Level
    success: float


def _percent(value: float) -> str:
    return f"{100 * value:.0f}"


def build_online_prompt(
    variant: Variant | str,
    examples: list[LearnableExample],
    *,
    target: float,
    json_reply: bool,
) -> Prompt:
    """The generator's chat messages of online re-grounding (ours, docs/vlm.md): the thesis'
    Appendix A prompt with `variant`'s goal (which names `target`, the success rate to aim at,
    V-SFL's alpha) and, in place of its one example, each of `examples` with the agent's
    success rate on it. Text only (no picture). Raises `UserError` for a variant that does not
    take learnable examples, no example, or a rate outside [0, 1]."""
    if isinstance(variant, str):
        variant = get_variant(variant)
    if not variant.learnable_examples:
        raise UserError(f"variant {variant.name} takes one example, not the policy's learnable levels; "
                        f"choose one of: {', '.join(n for n, v in variants().items() if v.learnable_examples)}")
    if not examples:
        raise UserError("an online prompt needs at least one example level")
    for example in [*examples, LearnableExample("target", examples[0].level, target)]:
        if not 0.0 <= example.success <= 1.0:
            raise UserError(f"success rate of {example.name} must be in [0, 1], got {example.success}")
    pieces = _config()["pieces"]
    shown = "".join(
        _substitute(pieces["learnable_example"], example_name=e.name, success_percent=_percent(e.success),
                    example_json=level_prompt_json(e.level))
        for e in examples
    )  # fmt: skip
    example_section = _substitute(pieces["learnable_examples_section"], examples=shown)
    if json_reply:
        format_section = pieces["format_json_think" if variant.think else "format_json"]
    else:
        format_section = pieces["format_tags_think" if variant.think else "format_tags"]
    goal = _substitute(variant.goal, target_percent=_percent(target))
    text = _substitute(
        _read("generator.txt"), goal=goal, example_section=example_section, format_section=format_section
    ).rstrip("\n")
    return Prompt(_user_message(text, None), images_sent=0)


def build_evaluator_prompt(
    level: Level, *, vision: bool, json_reply: bool, visual: bool = True, level_image: Any | None = None
) -> Prompt:
    """The evaluator's chat messages (Appendix A, "VLM as evaluator prompt") for `level`.

    The level's picture is attached when `visual` and the model can see (`vision`).
    """
    pieces = _config()["pieces"]
    notes: list[str] = []
    attach = visual and vision
    if visual and not vision:
        notes.append("the model is declared text-only: no image sent")
    text = _substitute(
        _read("evaluator.txt"),
        level_json=level_prompt_json(level),
        image_note=pieces["image_note"].replace("given game config", "game config") if attach else "",
        format_section=pieces["evaluator_format_json" if json_reply else "evaluator_format_tags"],
    ).rstrip("\n")
    image_url = None
    if attach:
        image_url = image_data_url(level_image if level_image is not None else render_example(level))
    return Prompt(_user_message(text, image_url), images_sent=int(image_url is not None), notes=tuple(notes))
