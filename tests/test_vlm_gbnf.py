"""The JSON-schema -> GBNF compiler: integer ranges checked exhaustively, grammar accepted by llama.cpp."""

from __future__ import annotations

import json
import re

import pytest

from vsfl.game.builtin import template
from vsfl.generators.vlm.gbnf import integer_range, schema_to_gbnf
from vsfl.generators.vlm.schemas import evaluator_reply_schema, generator_reply_schema, level_schema

_TOKEN = re.compile(r'"((?:[^"\\]|\\.)*)"|(\[[^\]]*\])|([()|])|(\{\d+,\d+\}|[*+?])|\s+')


def gbnf_expression_to_regex(expression: str, rules: dict[str, str] | None = None) -> str:
    """Translate the GBNF subset the compiler emits (literals, classes, groups, alternation,
    repetition, rule references) into a Python regex, expanding rule references."""
    rules = rules or {}
    out = []
    position = 0
    while position < len(expression):
        match = _TOKEN.match(expression, position)
        if match is None:
            name = re.match(r"[A-Za-z0-9-]+", expression[position:]).group(0)
            out.append("(?:" + gbnf_expression_to_regex(rules[name], rules) + ")")
            position += len(name)
            continue
        literal, char_class, punct, repeat = match.groups()
        if literal is not None:
            out.append(re.escape(json.loads(f'"{literal}"')))
        elif char_class is not None:
            out.append(char_class.encode().decode("unicode_escape"))
        elif punct is not None:
            out.append("(?:" if punct == "(" else punct)
        elif repeat is not None:
            out.append(repeat)
        position = match.end()
    return "".join(out)


def grammar_regex(grammar: str) -> re.Pattern:
    rules = dict(line.split(" ::= ", 1) for line in grammar.strip().splitlines())
    return re.compile(gbnf_expression_to_regex(rules["root"], rules))


@pytest.mark.parametrize(("low", "high"), [(0, 600), (1, 300), (5, 60), (0, 9), (7, 7), (10, 99), (95, 105), (1, 100)])
def test_integer_range_matches_exactly_the_range(low, high):
    pattern = re.compile(gbnf_expression_to_regex(integer_range(low, high)))
    matched = [n for n in range(1200) if pattern.fullmatch(str(n))]
    assert matched == list(range(low, high + 1))
    assert not pattern.fullmatch("007") and not pattern.fullmatch("-1")


def test_integer_range_refuses_negative_bounds():
    with pytest.raises(ValueError):
        integer_range(-1, 5)


def test_generator_grammar_accepts_compact_template_and_rejects_out_of_world():
    pattern = grammar_regex(schema_to_gbnf(generator_reply_schema(True, 60, (5, 60))))
    config = {"block": [[[[int(v) for v in a], [int(v) for v in b]], e] for (a, b), e in
                        zip(template().blocks, template().eli)], "ball": [[120, 120, 20]]}  # fmt: skip
    reply = {"think": "a ramp", "description": "the template", "new_game_config": config}
    text = json.dumps(reply, separators=(",", ":"))
    assert pattern.fullmatch(text)
    assert not pattern.fullmatch(text.replace("[120,120,20]", "[120,120,200]"))  # radius > 60
    assert not pattern.fullmatch(text.replace("[[100,150]", "[[700,150]"))  # x > 600
    assert not pattern.fullmatch(text.replace('"a ramp"', '"' + "x" * 61 + '"'))  # think too long
    assert not pattern.fullmatch(text.replace(",1]", ",2]", 1))  # eli not 0/1
    twelve_blocks = dict(reply, new_game_config=dict(config, block=config["block"] + config["block"][:4]))
    assert not pattern.fullmatch(json.dumps(twelve_blocks, separators=(",", ":")))


def test_evaluator_grammar_bounds_the_score():
    pattern = grammar_regex(schema_to_gbnf(evaluator_reply_schema(None)))
    assert pattern.fullmatch('{"think":"t","evaluation":"e","score":100}')
    assert not pattern.fullmatch('{"think":"t","evaluation":"e","score":0}')
    assert not pattern.fullmatch('{"think":"t","evaluation":"e","score":101}')


def test_unsupported_schemas_raise():
    with pytest.raises(ValueError, match="optional properties"):
        schema_to_gbnf({"type": "object", "properties": {"a": {"type": "integer"}}, "required": []})
    with pytest.raises(ValueError, match="unsupported schema type"):
        schema_to_gbnf({"type": "number"})


def test_rule_names_are_valid_gbnf_and_all_defined():
    # llama.cpp allows only [A-Za-z0-9-] in rule names (an underscore fails to parse at run time).
    for schema in (generator_reply_schema(True, 60, (5, 60)), generator_reply_schema(False), evaluator_reply_schema(40),
                   level_schema()):  # fmt: skip
        grammar = schema_to_gbnf(schema)
        rules = dict(line.split(" ::= ", 1) for line in grammar.strip().splitlines())
        assert next(iter(rules)) == "root"
        assert all(re.fullmatch(r"[A-Za-z0-9-]+", name) for name in rules)
        for body in rules.values():
            bare = re.sub(r'"(?:[^"\\]|\\.)*"|\[[^\]]*\]|\{\d+,\d+\}', " ", body)
            for name in re.findall(r"[A-Za-z][A-Za-z0-9-]*", bare):
                assert name in rules, f"{name} referenced but not defined"
