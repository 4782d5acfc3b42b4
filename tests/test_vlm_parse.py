"""Reply parsing: both reply forms, both block formats, fences, and every rejection reason."""

from __future__ import annotations

import json

import pytest

from vsfl.game.builtin import template
from vsfl.generators.vlm.parse import (
    REJECTION_REASONS,
    parse_generation_reply,
    parse_score_reply,
    strip_code_fence,
    tag_content,
)

TEMPLATE_HASH = template().stable_hash()
PER_BLOCK = json.dumps(template().to_per_block_dict())
IPHYRE_FORM = json.dumps(template().to_dict())

# Appendix B prints the template with trailing commas; a model copying that style must still parse.
THESIS_SAMPLE_WITH_TRAILING_COMMAS = """{
  "block": [
    [[100.0, 150.0], [330.0, 200.0]],
    [[160.0, 100.0], [160.0, 130.0]],
    [[100.0, 400.0], [250.0, 400.0]],
    [[350.0, 400.0], [500.0, 400.0]],
    [[500.0, 300.0], [500.0, 380.0]],
    [[250.0, 360.0], [250.0, 380.0]],
    [[350.0, 360.0], [350.0, 380.0]],
    [[100.0, 300.0], [100.0, 380.0]],
  ],
  "ball": [[120.0, 120.0, 20.0]],
  "eli": [1, 1, 0, 0, 0, 0, 0, 0, 0],
  "dynamic": [0, 0, 0, 0, 0, 0, 0, 0, 1],
}"""


def test_tag_reply_with_fenced_per_block_config():
    text = f"<think>keep it</think>\n<description>same</description>\n<new_game_config>\n```json\n{PER_BLOCK}\n```\n</new_game_config>"
    parsed = parse_generation_reply(text)
    assert parsed.accepted and parsed.reason is None
    assert parsed.level.stable_hash() == TEMPLATE_HASH
    assert (parsed.think, parsed.description) == ("keep it", "same")


def test_tag_reply_with_iphyre_form_and_trailing_commas():
    parsed = parse_generation_reply(f"<new_game_config>{THESIS_SAMPLE_WITH_TRAILING_COMMAS}</new_game_config>")
    assert parsed.accepted and parsed.level.stable_hash() == TEMPLATE_HASH
    assert parsed.think is None and parsed.description is None


def test_tags_are_case_insensitive_and_the_last_may_be_unclosed():
    parsed = parse_generation_reply(f"<THINK>x</THINK><New_Game_Config>\n```\n{IPHYRE_FORM}\n```")
    assert parsed.accepted and parsed.think == "x"


def test_json_schema_reply_form():
    reply = json.dumps({"think": "t", "description": "d", "new_game_config": template().to_per_block_dict()})
    parsed = parse_generation_reply(reply)
    assert parsed.accepted and (parsed.think, parsed.description) == ("t", "d")
    as_string = json.dumps({"description": "d", "new_game_config": PER_BLOCK})
    assert parse_generation_reply(as_string).level.stable_hash() == TEMPLATE_HASH
    fenced_with_prose = "Here it is:\n```json\n" + reply + "\n```\nEnjoy."
    assert parse_generation_reply(fenced_with_prose).accepted


def test_bare_config_is_accepted():
    assert parse_generation_reply(IPHYRE_FORM).level.stable_hash() == TEMPLATE_HASH


@pytest.mark.parametrize(
    ("text", "reason", "detail_part"),
    [
        ("", "empty_reply", "no text"),
        ("   \n", "empty_reply", "no text"),
        ("I think a good level has a ramp.", "no_config", "no <new_game_config>"),
        ("<new_game_config>{'block': [}</new_game_config>", "json_syntax", "line 1 column"),
        ("<new_game_config></new_game_config>", "json_syntax", "empty"),
        ("<new_game_config>[1, 2]</new_game_config>", "level_format", "expected a JSON object"),
        ('<new_game_config>{"block": [[[0, 0], [10, 0]]]}</new_game_config>', "level_format", "ball: missing"),
        ('{"think": "t", "description": "d"}', "no_config", "keys: description, think"),
        ("[1, 2, 3]", "no_config", "list"),
    ],
)
def test_unreadable_replies_are_rejected_with_a_reason(text, reason, detail_part):
    parsed = parse_generation_reply(text)
    assert not parsed.accepted
    assert parsed.reason == reason and reason in REJECTION_REASONS
    assert detail_part in parsed.detail and "\n" not in parsed.detail


def test_invalid_level_names_the_field():
    config = template().to_per_block_dict()
    config["block"][0][0][1] = [700, 200]
    parsed = parse_generation_reply(json.dumps({"description": "d", "new_game_config": config}))
    assert parsed.reason == "invalid_level"
    assert parsed.detail == "block[0][1][0]: 700 is outside the world [0, 600]"


def test_too_many_eliminable_blocks_is_invalid():
    blocks = [[[[10 + 40 * i, 100], [30 + 40 * i, 100]], 1] for i in range(7)]
    parsed = parse_generation_reply(json.dumps({"block": blocks, "ball": [[300, 50, 10]]}))
    assert parsed.reason == "invalid_level" and "7 eliminable blocks; at most 6" in parsed.detail


def test_fence_and_tag_helpers():
    assert strip_code_fence("```json\n{}\n```") == "{}"
    assert strip_code_fence("```\n[1]") == "[1]"
    assert strip_code_fence("  plain ") == "plain"
    assert tag_content("<a> x </a>", "a") == "x"
    assert tag_content("<a> x", "a") is None
    assert tag_content("<a> x", "a", allow_unclosed=True) == "x"


@pytest.mark.parametrize(
    ("text", "score"),
    [
        ("<think>ok</think><evaluation>fine</evaluation><score>87</score>", 87),
        ("<score> 87/100 </score>", 87),
        ("<score>Score: 42.0</score>", 42),
        ('{"think": "t", "evaluation": "e", "score": 1}', 1),
        ('```json\n{"score": 100}\n```', 100),
        ('The answer: {"score": "55"}', 55),
    ],
)
def test_scores_parse(text, score):
    assert parse_score_reply(text).score == score


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("<score>0</score>", "bad_score"),
        ("<score>101</score>", "bad_score"),
        ("<score>high</score>", "bad_score"),
        ('{"score": true}', "bad_score"),
        ("a fine level", "no_score"),
        ('{"evaluation": "good"}', "no_score"),
        ("", "empty_reply"),
    ],
)
def test_bad_scores_are_rejected(text, reason):
    parsed = parse_score_reply(text)
    assert parsed.score is None and parsed.reason == reason


def test_score_reply_keeps_think_and_evaluation():
    parsed = parse_score_reply("<think>hmm</think><evaluation>too easy</evaluation><score>30</score>")
    assert (parsed.think, parsed.evaluation, parsed.score) == ("hmm", "too easy", 30)
