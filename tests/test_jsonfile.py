"""`vsfl.game.jsonfile`, the one reader of level, plan and pool JSON: encodings, nesting,
numbers, one-line errors."""

from __future__ import annotations

import json
import sys

import pytest

from vsfl.errors import UserError
from vsfl.game.jsonfile import MAX_NESTING, JsonInputError, decode, parse, read_json
from vsfl.game.level import Level, LevelFormatError


def error_of(call, *args) -> str:
    with pytest.raises(JsonInputError) as info:
        call(*args)
    assert isinstance(info.value, UserError)
    message = str(info.value)
    assert "\n" not in message
    return message


# ----------------------------------------------------------------------------- encodings
def test_utf8_with_or_without_a_bom_reads_the_same():
    assert decode('{"a": "é"}'.encode()) == decode(b"\xef\xbb\xbf" + '{"a": "é"}'.encode()) == '{"a": "é"}'
    assert parse("\ufeff[1]") == [1]


@pytest.mark.parametrize(
    "data, message",
    [
        ("[1]".encode("utf-16"), "f.json: file: UTF-16 text; save it as UTF-8"),
        ("[1]".encode("utf-16-be"), "f.json: file: NUL byte at byte 0 (UTF-16 or binary?); save it as UTF-8 text"),
        ("[1]".encode("utf-32"), "f.json: file: UTF-32 text; save it as UTF-8"),
        ('["é"]'.encode("latin-1"), "f.json: file: not UTF-8 text (byte 2)"),
    ],
)
def test_other_encodings_are_refused_naming_the_file(data, message):
    assert error_of(decode, data, "f.json") == message


def test_a_str_that_was_not_utf8_is_refused():  # argv bytes that are not UTF-8 arrive as lone surrogates
    assert error_of(parse, "[\udcff]", "--plan") == "--plan: file: not UTF-8 text (character 1)"


def test_read_json_names_missing_and_unreadable_files(tmp_path):
    assert error_of(read_json, tmp_path / "no.json") == f"{tmp_path / 'no.json'}: file: no such file"
    assert error_of(read_json, tmp_path) == f"{tmp_path}: file: is a directory, not a file"
    (tmp_path / "ok.json").write_bytes(b"\xef\xbb\xbf[1, 2]")
    assert read_json(tmp_path / "ok.json") == [1, 2]


# ----------------------------------------------------------------------------- nesting
def test_nesting_up_to_the_limit_reads_and_one_more_is_refused():
    assert parse("[" * MAX_NESTING + "]" * MAX_NESTING) is not None
    deeper = "[" * (MAX_NESTING + 1) + "]" * (MAX_NESTING + 1)
    assert error_of(parse, deeper, "x") == f"x: json: nested deeper than {MAX_NESTING} arrays/objects"


@pytest.mark.parametrize("opening", ["[", '{"a":'])
def test_nesting_far_past_the_recursion_limit_is_refused_before_parsing(opening):
    deep = opening * 100_000 + ("]" if opening == "[" else "}") * 100_000
    assert 100_000 > sys.getrecursionlimit()
    assert error_of(parse, deep).startswith("json: nested deeper than")
    assert error_of(parse, opening * 100_000).startswith("json: nested deeper than")  # unclosed too


def test_brackets_inside_strings_do_not_count():
    text = json.dumps({"raw_reply": "[" * 1000 + '\\"{' * 500, "x": [[1]]})
    assert parse(text)["x"] == [[1]]


# ----------------------------------------------------------------------------- numbers
@pytest.mark.parametrize(
    "text, value",
    [
        ("[1.7976931348623157e308]", 1.7976931348623157e308),
        ("[-1e308]", -1e308),
        ("[1e-400]", 0.0),  # underflows to zero: a finite float
        ("[" + "9" * 300 + "]", int("9" * 300)),
        ('["NaN", "Infinity", "' + "9" * 400 + '"]', ["NaN", "Infinity", "9" * 400]),  # strings are strings
    ],
)
def test_numbers_a_float_holds_read(text, value):
    result = parse(text)
    assert (result if isinstance(value, list) else result[0]) == value


@pytest.mark.parametrize(
    "text, message",
    [
        ('{"block": [[[1, ' + "9" * 400 + "]]]}", "block[0][0][1]: number out of range"),
        ("[" + "9" * 309 + "]", "[0]: number out of range"),  # 1e309 > the largest float
        ('{"a": {"b": [' + "-" + "1" * 5000 + "]}}", "a.b[0]: number out of range"),  # past int's 4300 digits
        ("[1e400]", "[0]: number out of range"),
        ("[-1.5E+999]", "[0]: number out of range"),
        ('{"ball": [[NaN, 1, 2]]}', "ball[0][0]: NaN is not a finite number (JSON has no NaN)"),
        ("[Infinity]", "[0]: Infinity is not a finite number (JSON has no Infinity)"),
        ("[1, -Infinity]", "[1]: -Infinity is not a finite number (JSON has no -Infinity)"),
        ("1e999", "value: number out of range"),
    ],
)
def test_numbers_out_of_range_or_not_finite_are_refused_naming_the_field(text, message):
    assert error_of(parse, text, "lv.json") == f"lv.json: {message}"


def test_syntax_errors_name_line_and_column():
    assert error_of(parse, '{"a": [1,,]}') == "json: Expecting value at line 1 column 10"


# ----------------------------------------------------------------------------- through Level
def test_level_reading_uses_the_reader(tmp_path):
    path = tmp_path / "lv.json"
    level = Level.from_dict({"block": [], "ball": [[5, 6, 7]], "eli": [0]})
    path.write_bytes(b"\xef\xbb\xbf" + level.to_json().encode())
    assert Level.load(path).balls == ((5.0, 6.0, 7.0),)
    path.write_text('{"block": [], "ball": [[5, 6, ' + "7" * 400 + ']], "eli": [0]}')
    with pytest.raises(LevelFormatError, match=r"lv\.json: ball\[0\]\[2\]: number out of range$"):
        Level.load(path)
    with pytest.raises(LevelFormatError, match=r"^json: nested deeper than"):
        Level.from_json("[" * 100_000)


def test_from_dict_refuses_ints_beyond_a_float_without_overflow_error():
    huge = 10**400
    for config, field in [
        ({"block": [[[1, huge], [2, 3]]], "ball": [[5, 6, 7]], "eli": [0, 0]}, "block[0][0][1]"),
        ({"block": [], "ball": [[5, 6, 7]], "eli": [huge]}, "eli[0]"),
        ({"block": [], "ball": [[5, 6, 7]], "eli": [0], "joint": [[0, huge]]}, "joint[0][1]"),
    ]:
        with pytest.raises(LevelFormatError) as info:
            Level.from_dict(config)
        assert str(info.value).startswith(f"{field}: ") and len(str(info.value)) < 100
