"""Level: reading both formats, JSON round trip, canonical hash, and every validation error."""

import json

import pytest

from vsfl.game.builtin import template
from vsfl.game.level import InvalidLevel, Level, LevelFormatError, fast_backend_refusal
from vsfl.game.level_arrays import UnsupportedLevel, from_level, stack, to_level, unstack

TEMPLATE = {
    "block": [[[100.0, 150.0], [330.0, 200.0]], [[160.0, 100.0], [160.0, 130.0]], [[100.0, 400.0], [250.0, 400.0]]],
    "ball": [[120.0, 120.0, 20.0]],
    "eli": [1, 1, 0, 0],
    "dynamic": [0, 0, 0, 1],
}


def fields(level: Level) -> set[str]:
    return {p.field for p in level.validate()}


def test_template_is_valid_and_matches_appendix_b():
    lv = template()
    assert lv.is_valid()
    assert lv.num_blocks == 8 and lv.balls == ((120.0, 120.0, 20.0),)
    assert lv.eliminable_blocks == (0, 1)
    assert lv.dynamic == (0,) * 8 + (1,)


def test_per_block_form_is_normalised():
    per_block = {"block": [[[[100, 150], [330, 200]], 1], [[[100, 400], [250, 400]], 0]], "ball": [[120, 120, 20]]}
    lv = Level.from_dict(per_block)
    assert lv.eli == (1, 0, 0) and lv.dynamic == (0, 0, 1)
    assert lv.blocks[0] == ((100.0, 150.0), (330.0, 200.0))
    assert Level.from_dict(lv.to_per_block_dict()) == lv


def test_json_round_trip_and_file(tmp_path):
    lv = Level.from_dict(TEMPLATE)
    assert Level.from_json(lv.to_json()) == lv
    path = tmp_path / "l.json"
    lv.save(path)
    assert Level.load(path) == lv
    assert json.loads(path.read_text()) == lv.to_dict()


def test_canonical_hash_ignores_block_and_endpoint_order_only():
    lv = Level.from_dict(TEMPLATE)
    reordered = Level.from_dict({
        "block": [TEMPLATE["block"][2], [TEMPLATE["block"][0][1], TEMPLATE["block"][0][0]], TEMPLATE["block"][1]],
        "ball": TEMPLATE["ball"], "eli": [0, 1, 1, 0], "dynamic": [0, 0, 0, 1],
    })
    assert reordered.stable_hash() == lv.stable_hash()
    moved = lv.replace(balls=((121.0, 120.0, 20.0),))
    assert moved.stable_hash() != lv.stable_hash()
    flipped = lv.replace(eli=(0, 1, 0, 0))
    assert flipped.stable_hash() != lv.stable_hash()
    assert len(lv.stable_hash()) == 16
    # Stable across runs: a fixed value.
    assert template().stable_hash() == "4d00e1b0bdca0845"


@pytest.mark.parametrize(
    "change, field",
    [
        (lambda d: d["block"][0][0].__setitem__(0, float("nan")), "block[0][0][0]"),
        (lambda d: d["block"][1][1].__setitem__(1, 601.0), "block[1][1][1]"),
        (lambda d: d["block"][2].__setitem__(1, list(d["block"][2][0])), "block[2]"),
        (lambda d: d["ball"][0].__setitem__(0, -1.0), "ball[0][0]"),
        (lambda d: d["ball"][0].__setitem__(2, 0.0), "ball[0][2]"),
        (lambda d: d["ball"][0].__setitem__(2, float("inf")), "ball[0][2]"),
        (lambda d: d.__setitem__("eli", [1, 1, 0]), "eli"),
        (lambda d: d.__setitem__("dynamic", [0, 0, 0, 1, 1]), "dynamic"),
        (lambda d: d["eli"].__setitem__(2, 2), "eli[2]"),
        (lambda d: d["eli"].__setitem__(3, 1), "eli[3]"),
        (lambda d: (d["dynamic"].__setitem__(0, 1)), "eli[0]"),
        (lambda d: d["dynamic"].__setitem__(3, 0), "dynamic[3]"),
        (lambda d: d.__setitem__("ball", []), "ball"),
        (lambda d: d.__setitem__("joint", [[0, 9]]), "joint[0][1]"),
        (lambda d: d.__setitem__("spring", [[1, 1]]), "spring[0]"),
    ],
)
def test_each_validation_error_names_its_field(change, field):
    data = json.loads(json.dumps(TEMPLATE))
    change(data)
    lv = Level.from_dict(data)
    assert field in fields(lv), [str(p) for p in lv.validate()]
    with pytest.raises(InvalidLevel, match=field.replace("[", r"\[").replace("]", r"\]")):
        lv.check()


def test_object_and_eliminable_limits():
    blocks = [[[10.0 + 40 * i, 100.0], [30.0 + 40 * i, 100.0]] for i in range(12)]
    lv = Level.from_dict({"block": blocks, "ball": [[300, 50, 10]], "eli": [0] * 13, "dynamic": [0] * 12 + [1]})
    assert "block" in fields(lv)
    lv7 = Level.from_dict({"block": blocks[:7], "ball": [[300, 50, 10]], "eli": [1] * 7 + [0], "dynamic": [0] * 7 + [1]})
    assert "eli" in fields(lv7)
    ok = Level.from_dict({"block": blocks[:11], "ball": [[300, 50, 10]], "eli": [1] * 6 + [0] * 6, "dynamic": [0] * 11 + [1]})
    assert ok.is_valid()


@pytest.mark.parametrize(
    "data, field",
    [
        ([], "level"),
        ({"ball": [[1, 2, 3]], "eli": [0]}, "block"),
        ({"block": [], "eli": [0]}, "ball"),
        ({"block": "x", "ball": [[1, 2, 3]], "eli": [0]}, "block"),
        ({"block": [[[1, 2], [3]]], "ball": [[1, 2, 3]], "eli": [0, 0]}, "block[0][1]"),
        ({"block": [[[1, 2], [3, "a"]]], "ball": [[1, 2, 3]], "eli": [0, 0]}, "block[0][1][1]"),
        ({"block": [], "ball": [[1, 2]], "eli": [0]}, "ball[0]"),
        ({"block": [], "ball": [[1, 2, 3]]}, "eli"),
        ({"block": [], "ball": [[1, 2, 3]], "eli": ["yes"]}, "eli[0]"),
        ({"block": [], "ball": [[1, 2, 3]], "eli": [0], "colour": 1}, "colour"),
        ({"block": [], "ball": [[1, 2, 3]], "eli": [0], "joint": [[0, 0.5]]}, "joint[0][1]"),
    ],
)
def test_unreadable_structures_raise_one_line_format_errors(data, field):
    with pytest.raises(LevelFormatError) as info:
        Level.from_dict(data)
    assert str(info.value).startswith(field)
    assert "\n" not in str(info.value)


def test_json_syntax_error_and_missing_file(tmp_path):
    with pytest.raises(LevelFormatError, match="json: .* line 1 column"):
        Level.from_json("{not json")
    with pytest.raises(LevelFormatError, match=r"missing\.json: file: no such file"):
        Level.load(tmp_path / "missing.json")


def test_fast_backend_refuses_what_it_cannot_run():
    assert fast_backend_refusal(template()) is None
    two_balls = Level.from_dict({"block": [[[0, 500], [600, 500]]], "ball": [[100, 100, 10], [200, 100, 10]],
                                 "eli": [0, 0, 0], "dynamic": [0, 1, 1]})
    assert two_balls.is_valid()
    assert "2 balls" in fast_backend_refusal(two_balls)
    dynamic_block = Level.from_dict({"block": [[[0, 500], [600, 500]]], "ball": [[100, 100, 10]],
                                     "eli": [0, 0], "dynamic": [1, 1]})
    assert "dynamic block" in fast_backend_refusal(dynamic_block)
    with pytest.raises(UnsupportedLevel, match="--backend pymunk"):
        from_level(dynamic_block)


def test_level_arrays_round_trip():
    lv = template()
    arrays = from_level(lv)
    assert to_level(arrays) == lv
    assert unstack(stack([lv, lv]))[1] == lv
