"""The append-only pool store: dedup, torn tails, crash between log and pool, load_pool."""

from __future__ import annotations

import json

import pytest

from vsfl.errors import UserError
from vsfl.game.builtin import template
from vsfl.generators.vlm.pool import PoolWriter, default_log_path, load_pool, read_records


def level_with_ball_x(x: float):
    return template().replace(balls=((x, 120.0, 20.0),))


def accepted(attempt: int, x: float) -> dict:
    level = level_with_ball_x(x)
    return {"attempt": attempt, "generator": "test", "status": "accepted", "reason": None,
            "level": level.to_dict(), "level_hash": level.stable_hash()}  # fmt: skip


def rejected(attempt: int, reason: str = "json_syntax") -> dict:
    return {"attempt": attempt, "generator": "test", "status": "rejected", "reason": reason, "level": None}


def test_default_log_path():
    assert default_log_path("pools/default.jsonl").as_posix() == "pools/default.log.jsonl"
    assert default_log_path("pool.txt").as_posix() == "pool.txt.log.jsonl"


def test_writer_keeps_every_attempt_and_dedups_the_pool(tmp_path):
    pool = tmp_path / "p.jsonl"
    with PoolWriter(pool) as writer:
        writer.add(accepted(0, 130))
        writer.add(rejected(1))
        duplicate = writer.add(accepted(2, 130))
        writer.add(accepted(3, 140))
        assert writer.accepted == 2 and writer.next_attempt == 4
    assert duplicate["status"] == "rejected" and duplicate["reason"] == "duplicate"
    assert duplicate["detail"] == "same scene as attempt 0"
    log = read_records(default_log_path(pool))
    assert [r["attempt"] for r in log] == [0, 1, 2, 3]
    assert [r["status"] for r in log] == ["accepted", "rejected", "rejected", "accepted"]
    assert [r["attempt"] for r in read_records(pool)] == [0, 3]
    levels = load_pool(pool)
    assert [lv.balls[0][0] for lv in levels] == [130.0, 140.0]
    assert load_pool(default_log_path(pool)) == levels  # the log reads the same


def test_reopening_resumes_the_counts(tmp_path):
    pool = tmp_path / "p.jsonl"
    with PoolWriter(pool) as writer:
        writer.add(accepted(0, 130))
        writer.add(rejected(1, "invalid_level"))
    with PoolWriter(pool) as writer:
        assert (writer.accepted, writer.next_attempt, writer.stats.attempts) == (1, 2, 2)
        assert writer.stats.rejected == {"invalid_level": 1}
        assert writer.add(accepted(2, 130))["reason"] == "duplicate"  # dedup survives reopening


def test_torn_last_line_is_cut_and_the_rest_kept(tmp_path):
    pool = tmp_path / "p.jsonl"
    with PoolWriter(pool) as writer:
        writer.add(accepted(0, 130))
    log = default_log_path(pool)
    intact = log.read_text()
    with log.open("a") as handle:
        handle.write('{"attempt": 1, "status": "acc')  # killed mid-write
    assert len(read_records(log)) == 1  # readers skip it
    with PoolWriter(pool) as writer:
        assert writer.next_attempt == 1
        writer.add(accepted(1, 150))
    text = log.read_text()
    assert text.startswith(intact) and text.count("\n") == 2
    assert [r["attempt"] for r in read_records(log)] == [0, 1]


def test_accepted_record_missing_from_the_pool_is_recovered(tmp_path):
    pool = tmp_path / "p.jsonl"
    with PoolWriter(pool) as writer:
        writer.add(accepted(0, 130))
    # Killed after the log line was written, before the pool line.
    with default_log_path(pool).open("a") as handle:
        handle.write(json.dumps(accepted(1, 160)) + "\n")
    with PoolWriter(pool) as writer:
        assert writer.recovered == 1 and writer.accepted == 2
    assert [r["attempt"] for r in read_records(pool)] == [0, 1]
    with PoolWriter(pool) as writer:
        assert writer.recovered == 0  # nothing duplicated on the next open


def test_malformed_line_in_the_middle_is_an_error(tmp_path):
    pool = tmp_path / "p.jsonl"
    pool.write_text(json.dumps(accepted(0, 130)) + "\nnot json\n" + json.dumps(accepted(1, 140)) + "\n")
    with pytest.raises(UserError, match=r"p\.jsonl:2: not a JSON record"):
        load_pool(pool)


def test_accepted_record_with_a_bad_level_is_an_error(tmp_path):
    pool = tmp_path / "p.jsonl"
    record = accepted(0, 130)
    record["level"]["ball"] = [[900, 120, 20]]
    pool.write_text(json.dumps(record) + "\n")
    with pytest.raises(UserError, match="record 1 \\(accepted\\) has no valid level"):
        load_pool(pool)


def test_missing_pool_file(tmp_path):
    with pytest.raises(UserError, match="no such pool file"):
        load_pool(tmp_path / "nope.jsonl")


def test_pool_and_log_must_differ(tmp_path):
    with pytest.raises(UserError, match="must be different files"):
        PoolWriter(tmp_path / "a.jsonl", tmp_path / "a.jsonl")


def test_accepted_record_needs_a_hash(tmp_path):
    with PoolWriter(tmp_path / "p.jsonl") as writer, pytest.raises(ValueError):
        writer.add({"attempt": 0, "status": "accepted", "level": template().to_dict()})


# ------------------------------------------------------------------ reading lines (vsfl.game.jsonfile)
def _pool_with_second_line(tmp_path, line: bytes):
    pool = tmp_path / "p.jsonl"
    pool.write_bytes(json.dumps(accepted(0, 130)).encode() + b"\n" + line + b"\n")
    return pool


@pytest.mark.parametrize(
    "replace, needle",
    [
        (("120.0", "1" + "0" * 400), r"p\.jsonl:2: level\.ball\[0\]\[1\]: number out of range"),
        (("120.0", "1" * 5000), r"p\.jsonl:2: level\.ball\[0\]\[1\]: number out of range"),
        (("120.0", "1e400"), r"p\.jsonl:2: level\.ball\[0\]\[1\]: number out of range"),
        (("120.0", "NaN"), r"p\.jsonl:2: level\.ball\[0\]\[1\]: NaN is not a finite number"),
        (('"level":', '"deep": ' + "[" * 100_000 + "]" * 100_000 + ', "level":'),
         r"p\.jsonl:2: not a JSON record \(nested deeper"),
    ],
    ids=["400_digits", "5000_digits", "1e400", "nan", "deep"],
)
def test_a_record_python_cannot_read_is_one_line(tmp_path, replace, needle):
    line = json.dumps(accepted(1, 120.5)).replace("120.5", "7").replace(" ", "")
    old, new = replace
    assert old in line
    pool = _pool_with_second_line(tmp_path, line.replace(old, new, 1).encode())
    with pytest.raises(UserError, match=needle) as info:
        load_pool(pool)
    assert "\n" not in str(info.value)


def test_pool_lines_must_be_utf8(tmp_path):
    pool = _pool_with_second_line(tmp_path, json.dumps(accepted(1, 140)).replace("test", "t\u00e9st").encode("latin-1"))
    with pytest.raises(UserError, match=r"p\.jsonl:2: file: not UTF-8 text"):
        load_pool(pool)
    pool.write_bytes((json.dumps(accepted(0, 130)) + "\n").encode("utf-16"))
    with pytest.raises(UserError, match=r"p\.jsonl:1: file: UTF-16 text"):
        load_pool(pool)


def test_a_utf8_bom_before_the_first_record_is_accepted(tmp_path):
    pool = tmp_path / "p.jsonl"
    pool.write_bytes(b"\xef\xbb\xbf" + json.dumps(accepted(0, 130)).encode() + b"\n")
    assert [lv.balls[0][0] for lv in load_pool(pool)] == [130.0]


def test_writer_writes_standard_json_only(tmp_path):
    pool = tmp_path / "p.jsonl"
    with PoolWriter(pool) as writer:
        writer.add(dict(accepted(0, 130), temperature=float("nan"), cost_usd=float("inf")))
    assert b"NaN" not in pool.read_bytes() and b"Infinity" not in pool.read_bytes()
    (record,) = read_records(pool)  # it reads back
    assert record["temperature"] is None and record["cost_usd"] is None
