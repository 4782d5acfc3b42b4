"""The online generator worker against a real OpenAI-compatible HTTP server on loopback with
scripted replies: every reply becomes an attempt record, accepted (grounded by the real random
policy, inside the band) or rejected with its reason; the prompt carries the trainer's examples;
a dead server or a garbled reply is a line in the log, never an exception; and the append-only
levels file survives a torn last line and damaged or duplicated lines."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import pytest
from vlm_http_server import FakeOpenAIServer, error, reply

from vsfl.experiments import online_files as F
from vsfl.experiments.online_worker import OnlineWorker, RandomPolicyGrounding
from vsfl.experiments.testsets import level_set, write_levels
from vsfl.game.builtin import template
from vsfl.game.level import Level
from vsfl.generators.vlm.pool import PoolWriter, read_records, record_checksum

ROLLOUTS = 32
IN_BAND = Level.from_dict({"block": [[[[100, 150], [330, 200]], 1], [[[160, 100], [160, 130]], 1],
                                     [[[100, 400], [250, 400]], 0], [[[350, 400], [500, 400]], 0]],
                           "ball": [[130, 120, 20]]})
NEVER = Level(blocks=(((200.0, 400.0), (400.0, 400.0)), ((200.0, 250.0), (200.0, 400.0)),
                      ((400.0, 250.0), (400.0, 400.0)), ((200.0, 250.0), (400.0, 250.0)),
                      ((450.0, 500.0), (550.0, 500.0))),
              balls=((300.0, 360.0, 20.0),), eli=(0, 0, 0, 0, 1, 0), dynamic=(0, 0, 0, 0, 0, 1)).check()
ALWAYS = Level(blocks=(((100.0, 400.0), (250.0, 400.0)), ((350.0, 400.0), (500.0, 400.0)),
                       ((450.0, 100.0), (550.0, 100.0))),
               balls=((300.0, 150.0, 20.0),), eli=(0, 0, 1, 0), dynamic=(0, 0, 0, 1)).check()


def tags(level: Level) -> str:
    return ("<think>a variation</think><description>one</description>"
            f"<new_game_config>{json.dumps(level.to_per_block_dict())}</new_game_config>")


def make_run(run_dir: Path, base_url: str | None = "http://127.0.0.1:1/v1", **changes) -> F.OnlineSettings:
    """A run folder as `vsfl train --online` leaves it for its worker: run.json, pool.json and
    the trainer's first examples file."""
    settings = F.OnlineSettings(base_url=base_url, model="fake-model", capacity=100, api_key_env=None,
                                rollouts=ROLLOUTS, **changes)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "run.json").write_text(json.dumps({"kind": "train", "online": settings.to_json(),
                                                  "curriculum": {"type": "VSFLConfig", "alpha": 0.3}}))
    write_levels(run_dir / "pool.json", level_set("pool", [("hole_hard", template()), ("in_band", IN_BAND)]))
    F.write_examples(run_dir / F.EXAMPLES_FILE, {
        "iteration": 6, "alpha": 0.3, "pool_size": 2, "capacity_left": 98,
        "examples": [{"pool_index": 0, "success": 0.35, "level": template().to_dict()},
                     {"pool_index": 1, "success": 0.2, "level": IN_BAND.to_dict()}]})
    return settings


@pytest.fixture(scope="module")
def grounding():
    return RandomPolicyGrounding(ROLLOUTS, seed=0)


def shifted(dx: int) -> Level:
    return Level.from_dict({**IN_BAND.to_dict(), "ball": [[130 + dx, 120, 20]]})


def test_every_reply_is_accepted_or_rejected_with_its_reason(tmp_path, grounding):
    assert 0.02 <= grounding(shifted(10)) <= 0.98  # the scripted levels' random-policy success, as built
    assert grounding(NEVER) == 0.0 and grounding(ALWAYS) == 1.0
    run_dir = tmp_path / "run"
    make_run(run_dir)
    with FakeOpenAIServer() as server:
        server.queue(reply(tags(shifted(10))), reply("I cannot do that"),
                     reply(tags(shifted(10)).replace("[[140.0, 120.0, 20.0]]", "[[900.0, 120.0, 20.0]]")),
                     reply(tags(template())), reply(tags(IN_BAND)), reply(tags(NEVER)), reply(tags(ALWAYS)),
                     reply(tags(shifted(10))), reply(tags(shifted(20))))
        worker = OnlineWorker.of_run(run_dir, ground=grounding, sleep=lambda s: None)
        made = worker.run(server.base_url, max_attempts=9)
        prompts = [r["messages"][0]["content"] for r in server.requests]
    assert made == 9
    records = read_records(run_dir / F.ATTEMPTS_FILE)
    assert [(r["status"], r["reason"]) for r in records] == [
        ("accepted", None), ("rejected", "no_config"), ("rejected", "invalid_level"),
        ("rejected", "copy_of_example"), ("rejected", "copy_of_example"), ("rejected", "out_of_band"),
        ("rejected", "out_of_band"), ("rejected", "duplicate"), ("accepted", None)]
    assert "0.00 over 32 episodes is outside [0.02, 0.98]" in records[5]["detail"]
    assert "1.00 over 32 episodes" in records[6]["detail"]
    assert all(r["examples_iteration"] == 6 for r in records)
    reader = F.AcceptedLevels(run_dir / F.LEVELS_FILE)
    accepted = reader.poll()
    assert [a.level for a in accepted] == [shifted(10), shifted(20)]
    assert all(0.02 <= a.record["random_success"] <= 0.98 and a.record["examples_iteration"] == 6 for a in accepted)
    # the prompt shows the trainer's examples with their success rates, and the target
    assert "The current agent solves it in 35% of its attempts." in prompts[0]
    assert "The current agent solves it in 20% of its attempts." in prompts[0]
    assert "about 30% of the time" in prompts[0]


def test_a_level_of_the_initial_pool_is_a_duplicate(tmp_path, grounding):
    run_dir = tmp_path / "run"
    make_run(run_dir)
    F.write_examples(run_dir / F.EXAMPLES_FILE, {"iteration": 2, "alpha": 0.3, "capacity_left": 5, "examples": [
        {"pool_index": 0, "success": 0.3, "level": template().to_dict()}]})
    with FakeOpenAIServer(reply(tags(IN_BAND))) as server:
        OnlineWorker.of_run(run_dir, ground=grounding, sleep=lambda s: None).run(server.base_url, max_attempts=1)
    (record,) = read_records(run_dir / F.ATTEMPTS_FILE)
    assert (record["reason"], record["detail"]) == ("duplicate", "same scene as level 1 of the initial pool")


def test_a_dead_server_and_failing_requests_are_log_lines_not_errors(tmp_path, grounding, capfd):
    run_dir = tmp_path / "run"
    make_run(run_dir)
    naps = []
    with FakeOpenAIServer(error(500, "boom")) as server:
        url = server.base_url
        worker = OnlineWorker.of_run(run_dir, ground=grounding, sleep=naps.append)
        assert worker.run(url, max_attempts=2) == 2
    records = read_records(run_dir / F.ATTEMPTS_FILE)
    assert [r["reason"] for r in records] == ["request_failed", "request_failed"]
    calls = iter([True, True, False])  # the server is gone now: the worker waits and tries again until told to stop
    worker = OnlineWorker.of_run(run_dir, ground=grounding, sleep=naps.append, alive=lambda c=calls: next(c))
    assert worker.run(url) == 0
    err = capfd.readouterr().err
    assert "request_failed" in err and "model unavailable: cannot reach the model server" in err
    assert all(len(line) < 400 for line in err.splitlines())
    assert naps[-2:] == [2.0, 4.0]  # backoff doubles while the server stays away


def test_the_worker_waits_for_examples_and_for_room_in_the_pool(tmp_path, grounding):
    run_dir = tmp_path / "run"
    make_run(run_dir)
    examples = F.read_examples(run_dir / F.EXAMPLES_FILE)
    (run_dir / F.EXAMPLES_FILE).unlink()
    with FakeOpenAIServer(reply(tags(shifted(10)))) as server:
        for _ in range(2):  # no examples file yet; then a full pool
            calls = itertools.chain([True] * 4, itertools.repeat(False))
            worker = OnlineWorker.of_run(run_dir, ground=grounding, sleep=lambda s: None, alive=lambda c=calls: next(c))
            assert worker.run(server.base_url) == 0
            F.write_examples(run_dir / F.EXAMPLES_FILE, dict(examples, capacity_left=0))
        assert server.requests == []


def test_the_levels_file_survives_a_torn_line_damage_and_duplicates(tmp_path):
    path = tmp_path / "levels.jsonl"
    with PoolWriter(path, tmp_path / "attempts.jsonl", checksum=True) as writer:
        for attempt, level in enumerate([shifted(10), shifted(20)]):
            writer.add({"attempt": attempt, "status": "accepted", "level": level.to_dict(),
                        "level_hash": level.stable_hash()})
    good = path.read_bytes()
    first, second = good.splitlines(keepends=True)
    damaged = json.loads(second)
    damaged["level"]["ball"][0][0] += 1  # a flipped digit: the checksum no longer matches
    duplicate = json.loads(first)
    duplicate["attempt"] = 9
    duplicate["checksum"] = record_checksum(duplicate)
    path.write_bytes(first + (json.dumps(damaged) + "\n").encode() + (json.dumps(duplicate) + "\n").encode()
                     + second + second[:40])
    reader = F.AcceptedLevels(path)
    entries = reader.poll()
    assert [e.level for e in entries] == [shifted(10), shifted(20)] and reader.damaged == 1
    assert reader.poll() == []  # the torn tail waits
    with path.open("ab") as f:
        f.write(b"\n")  # completing the torn line with garbage: a damaged line, not an entry
    assert reader.poll() == [] and reader.damaged == 2
    # a writer reopening the file cuts a torn tail before it appends; a reader sees the same entries
    path.write_bytes(good + second[:40])
    with PoolWriter(path, tmp_path / "attempts.jsonl", checksum=True) as writer:
        writer.add({"attempt": 5, "status": "accepted", "level": shifted(30).to_dict(),
                    "level_hash": shifted(30).stable_hash()})
    assert [e.level for e in F.AcceptedLevels(path).poll()] == [shifted(10), shifted(20), shifted(30)]
