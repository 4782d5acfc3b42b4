"""The online re-grounding prompt (ours): Appendix A's body with the current policy's most
learnable levels as examples, each with its success rate, and a goal naming the target rate."""

from __future__ import annotations

import tomllib
from importlib import resources

import pytest

from vsfl.errors import UserError
from vsfl.game.builtin import template
from vsfl.game.level import Level
from vsfl.generators.vlm.parse import loads_lenient
from vsfl.generators.vlm.prompts import (
    LearnableExample,
    build_generator_prompt,
    build_online_prompt,
    get_variant,
    level_prompt_json,
)

SHIFTED = Level.from_dict({"block": [[[[100, 150], [330, 200]], 1], [[[100, 400], [250, 400]], 0]],
                           "ball": [[140, 120, 20]]})


def examples():
    return [LearnableExample("learnable_1", template(), 0.31), LearnableExample("learnable_2", SHIFTED, 0.254)]


def test_online_prompt_shows_every_example_with_its_success_rate_and_the_target():
    text = build_online_prompt("online-think", examples(), target=0.3, json_reply=False).text
    assert text.startswith("You are an expert in game design.")
    assert "the agent would solve about 30% of the time" in text
    first, second = text.index("Game name: learnable_1"), text.index("Game name: learnable_2")
    assert first < second
    assert "Game name: learnable_1\nThe current agent solves it in 31% of its attempts." in text
    assert "Game name: learnable_2\nThe current agent solves it in 25% of its attempts." in text
    for example in examples():  # each example's config, in the prompt's per-block form, parses back
        shown = level_prompt_json(example.level)
        assert f"```json\n{shown}\n```" in text
        assert Level.from_dict(loads_lenient(shown)) == example.level
    assert "<think>Please use this area to think about your idea.</think>" in text  # tags: the thesis' format
    assert "${" not in text


def test_online_prompt_json_reply_and_no_think_variant():
    text = build_online_prompt("online", examples(), target=0.5, json_reply=True).text
    assert "about 50% of the time" in text
    assert '"new_game_config"' in text and '"think"' not in text and "<think>" not in text
    assert build_online_prompt("online", examples(), target=0.5, json_reply=True).images_sent == 0


def test_the_online_variants_are_marked_ours():
    config = tomllib.loads(resources.files("vsfl").joinpath("data/prompts/variants.toml").read_text())
    for name in ("online", "online-think"):
        assert config["variants"][name]["summary"].startswith("ours:")
        assert get_variant(name).learnable_examples
    assert not get_variant("variation-think").learnable_examples


def test_online_prompt_refuses_what_it_cannot_say():
    with pytest.raises(UserError, match="takes one example"):
        build_online_prompt("variation-think", examples(), target=0.3, json_reply=True)
    with pytest.raises(UserError, match="at least one example"):
        build_online_prompt("online-think", [], target=0.3, json_reply=True)
    with pytest.raises(UserError, match=r"must be in \[0, 1\]"):
        build_online_prompt("online-think", [LearnableExample("x", template(), 1.5)], target=0.3, json_reply=True)
    with pytest.raises(UserError, match="vsfl train --online"):
        build_generator_prompt("online-think", template(), vision=False, json_reply=True)

