"""Prompt variants: Appendix A text, the ablation flags, images only for seeing models."""

from __future__ import annotations

import base64
import importlib.util
import io

import pytest
from PIL import Image

from vsfl.errors import UserError
from vsfl.game.builtin import template
from vsfl.game.level import Level
from vsfl.generators.vlm.parse import loads_lenient
from vsfl.generators.vlm.prompts import (
    build_evaluator_prompt,
    build_generator_prompt,
    get_variant,
    level_prompt_json,
    variants,
)

APPENDIX_A_GOAL = "Generate a new game config by modifying the given game config as provided below."
APPENDIX_A_OPENING = (
    "You are an expert in game design. We have a game of a simulated square-shaped 2D world of size 600*600 "
    "consisting of some objects. The goal of the game is to drop the ball into the abyss (very bottom of the "
    "world) by eliminating blocks that can be eliminated within 15.0 seconds."
)
APPENDIX_A_FORMAT = (
    "<think>Please use this area to think about your idea.</think>\n"
    "<description>Put the description here.</description>\n"
    "<new_game_config>Put the new game config here.</new_game_config>"
)


def test_variant_table_matches_the_thesis_ablations():
    table = variants()
    flags = {name: (v.example, v.visual, v.think) for name, v in table.items()}
    assert flags == {
        "naive": (False, False, False),
        "variation": (True, False, False),
        "variation-think": (True, False, True),
        "variation-visual": (True, True, False),
        "variation-visual-think": (True, True, True),
        "shift": (True, True, True),
        "rotate": (True, True, True),
        "online-think": (True, False, True),
        "online": (True, False, False),
    }
    assert table["naive"].goal == "Generate a new game config."
    assert table["variation"].goal == APPENDIX_A_GOAL
    assert "shifting blocks" in table["shift"].goal and "rotating blocks" in table["rotate"].goal


def test_appendix_a_prompt_is_verbatim_with_tags():
    prompt = build_generator_prompt("variation-visual-think", template(), vision=False, json_reply=False)
    text = prompt.text
    assert text.startswith(APPENDIX_A_OPENING)
    assert f"**Your goal**: {APPENDIX_A_GOAL}" in text
    assert "The maximum number of blocks is 11. You can add or remove blocks." in text
    assert "If the agent do not want to eliminate a block" in text  # the thesis' wording, typo kept
    assert "Game name: hole_hard\nJSON config:\n```json\n{" in text
    assert text.endswith("Please follow the following format to respond:\n" + APPENDIX_A_FORMAT)


def test_example_in_the_prompt_reads_back_as_the_same_level():
    text = build_generator_prompt("variation", template(), vision=False, json_reply=False).text
    body = text.split("```json\n", 1)[1].split("\n```", 1)[0]
    assert body == level_prompt_json(template())
    assert Level.from_dict(loads_lenient(body)).stable_hash() == template().stable_hash()


def test_naive_prompt_has_no_example_and_no_think():
    text = build_generator_prompt("naive", template(), vision=True, json_reply=False).text
    assert "**Your goal**: Generate a new game config.\n" in text
    assert "The given game config" not in text and "hole_hard" not in text
    assert "<think>" not in text and "<new_game_config>Put the new game config here.</new_game_config>" in text


def test_json_reply_form_replaces_the_tags():
    text = build_generator_prompt("variation-think", template(), vision=False, json_reply=True).text
    assert "<new_game_config>" not in text
    assert '"think"' in text and '"new_game_config"' in text
    no_think = build_generator_prompt("variation", template(), vision=False, json_reply=True).text
    assert '"think"' not in no_think


def test_visual_variant_attaches_png_only_for_a_seeing_model():
    picture = Image.new("RGB", (60, 40), (255, 255, 255))
    seen = build_generator_prompt(
        "variation-visual-think", template(), vision=True, json_reply=False, example_image=picture
    )
    assert seen.images_sent == 1 and seen.notes == ()
    parts = seen.messages[0]["content"]
    assert [p["type"] for p in parts] == ["text", "image_url"]
    url = parts[1]["image_url"]["url"]
    assert url.startswith("data:image/png;base64,")
    decoded = Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1])))
    assert decoded.format == "PNG" and decoded.size == (60, 40)
    assert "The attached image is the visualization of the given game config" in seen.text

    blind = build_generator_prompt(
        "variation-visual-think", template(), vision=False, json_reply=False, example_image=picture
    )
    assert blind.images_sent == 0
    assert isinstance(blind.messages[0]["content"], str)
    assert "attached image" not in blind.text
    assert blind.notes == (
        "variant variation-visual-think is visual but the model is declared text-only: no image sent",
    )


def test_non_visual_variant_never_attaches_an_image():
    picture = Image.new("RGB", (8, 8))
    prompt = build_generator_prompt("variation", template(), vision=True, json_reply=False, example_image=picture)
    assert prompt.images_sent == 0 and isinstance(prompt.messages[0]["content"], str)


@pytest.mark.skipif(importlib.util.find_spec("vsfl.game.render") is None, reason="vsfl.game.render not written yet")
def test_visual_prompt_renders_the_example_itself():
    prompt = build_generator_prompt("shift", template(), vision=True, json_reply=False)
    url = prompt.messages[0]["content"][1]["image_url"]["url"]
    image = Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1])))
    assert image.size[0] > 0 and image.size[1] > 0


def test_any_level_can_be_the_example():
    other = template().replace(balls=((300.0, 50.0, 15.0),))
    text = build_generator_prompt("variation", other, example_name="my_level", vision=False, json_reply=False).text
    assert "Game name: my_level" in text and '"ball": [[300,50,15]]' in text


def test_example_the_format_cannot_express_is_refused():
    two_balls = template().replace(
        balls=((120.0, 120.0, 20.0), (300.0, 100.0, 20.0)), eli=template().eli + (0,), dynamic=template().dynamic + (1,)
    )
    with pytest.raises(UserError, match="2 balls"):
        build_generator_prompt("variation", two_balls, vision=False, json_reply=False)


def test_unknown_variant_is_a_one_line_error():
    with pytest.raises(UserError, match="unknown prompt variant 'fancy'; choose one of: naive, variation"):
        get_variant("fancy")


def test_evaluator_prompt_is_appendix_a():
    prompt = build_evaluator_prompt(template(), vision=False, json_reply=False)
    text = prompt.text
    assert "Please evaluate the given game config in terms of how much spatial reasoning learning opportunity" in text
    assert "The best game should be neither too easy nor too hard." in text
    assert level_prompt_json(template()) in text
    assert text.endswith(
        "<score>Put your score here. should be just a number between 1 and 100 (the bigger the better).</score>"
    )
    assert prompt.images_sent == 0 and prompt.notes == ("the model is declared text-only: no image sent",)
