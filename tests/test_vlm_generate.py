"""Filling pools through real HTTP: records and reasons, aborts, resume after a kill, the CLI."""

from __future__ import annotations

import base64
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner
from vlm_http_server import Answer, FakeOpenAIServer, error, level_reply_text, levels_by_request, reply

from vsfl.errors import UserError
from vsfl.game.builtin import template
from vsfl.game.level import Level
from vsfl.generators.vlm.client import ChatClient, Endpoint, Pricing
from vsfl.generators.vlm.pool import PoolWriter, default_log_path, load_pool, read_records
from vsfl.generators.vlm.run import (
    VlmGenerationSettings,
    attempt_seed,
    generate_sampled_pool,
    generate_vlm_pool,
)
from vsfl.generators.vlm.session import ModelSession

REPO = Path(__file__).resolve().parents[1]


def session_for(server: FakeOpenAIServer, **changes) -> ModelSession:
    settings = dict(base_url=server.base_url, model="fake-model", api_key_env=None, timeout_s=5.0, max_retries=0,
                    backoff_initial_s=0.01, backoff_max_s=0.02, concurrency=1, pricing=Pricing(2.0, 8.0))  # fmt: skip
    settings.update(changes)
    endpoint = Endpoint(**settings)
    return ModelSession(ChatClient(endpoint), endpoint, server.base_url, embedded=False)


SETTINGS = VlmGenerationSettings(variant="variation", example=template(), seed=3)


def test_every_reply_becomes_a_record_with_its_reason(tmp_path):
    invalid = level_reply_text(0).replace("[[120, 120, 20]]", "[[900, 120, 20]]")
    copy = "<new_game_config>" + json.dumps(template().to_per_block_dict()) + "</new_game_config>"
    with FakeOpenAIServer() as server:
        server.queue(
            reply(level_reply_text(0), prompt_tokens=1000, completion_tokens=100),
            reply("I cannot do that", prompt_tokens=1000, completion_tokens=5),
            reply(invalid), reply(copy), reply(level_reply_text(0)), reply(level_reply_text(1)),
        )  # fmt: skip
        with PoolWriter(tmp_path / "p.jsonl") as writer:
            stats = generate_vlm_pool(writer, session_for(server), SETTINGS, target=2, max_attempts=50)
    assert (stats.attempts, stats.accepted) == (6, 2)
    assert stats.rejected == {"no_config": 1, "invalid_level": 1, "copy_of_example": 1, "duplicate": 1}
    log = read_records(default_log_path(tmp_path / "p.jsonl"))
    assert [r["attempt"] for r in log] == [0, 1, 2, 3, 4, 5]
    assert [r["seed"] for r in log] == [attempt_seed(3, a) for a in range(6)]
    first = log[0]
    assert first["variant"] == "variation" and first["model"] == "fake-model" and first["temperature"] == 1.0
    assert (
        first["raw_reply"] == level_reply_text(0)
        and first["think"] == "move the ball by 0"
        and first["description"] == "variation 0"
    )
    assert (first["prompt_tokens"], first["completion_tokens"]) == (1000, 100)
    assert first["cost_usd"] == pytest.approx(1000 * 2e-6 + 100 * 8e-6)
    assert first["images_sent"] == 0 and first["request_attempts"] == 1 and first["latency_s"] >= 0
    assert log[2]["detail"] == "ball[0][0]: 900 is outside the world [0, 600]"
    pool = load_pool(tmp_path / "p.jsonl")
    assert [lv.balls[0][0] for lv in pool] == [120.0, 121.0]
    # The request is the prompt of the variant at temperature 1.0, in free text (thesis tags).
    body = server.requests[0]
    assert body["temperature"] == 1.0 and "response_format" not in body
    assert "Generate a new game config by modifying" in body["messages"][0]["content"]


def test_truncated_reply_is_named(tmp_path):
    with FakeOpenAIServer() as server:
        server.queue(lambda n, b: Answer(text='<new_game_config>{"block": [[[1', finish_reason="length"),
                     reply(level_reply_text(1)))  # fmt: skip
        with PoolWriter(tmp_path / "p.jsonl") as writer:
            stats = generate_vlm_pool(writer, session_for(server), SETTINGS, target=1, max_attempts=5)
    assert stats.rejected == {"truncated": 1}


def test_schema_constrained_run_sends_the_grammar_and_parses_json(tmp_path):
    config = template().to_per_block_dict()
    config["ball"] = [[200, 100, 20]]
    answer = json.dumps({"think": "t", "description": "d", "new_game_config": config})
    settings = VlmGenerationSettings(variant="variation-visual-think", example=template(), max_tokens=300,
                                     max_text_chars=40, radius_range=(5, 60))  # fmt: skip
    with FakeOpenAIServer(reply(answer)) as server, PoolWriter(tmp_path / "p.jsonl") as writer:
        generate_vlm_pool(writer, session_for(server, structured="gbnf"), settings, target=1, max_attempts=3)
    body = server.requests[0]
    assert body["grammar"].startswith("root ::= ") and body["max_tokens"] == 300
    assert isinstance(body["messages"][0]["content"], str)  # text-only model: no image
    record = read_records(tmp_path / "p.jsonl")[0]
    assert record["think"] == "t" and record["images_sent"] == 0
    assert record["notes"] == [
        "variant variation-visual-think is visual but the model is declared text-only: no image sent"
    ]
    assert record["constraints"] == {"max_text_chars": 40, "radius_range": [5, 60], "min_blocks": 1}


def test_run_stops_when_the_server_keeps_failing(tmp_path):
    with (FakeOpenAIServer(error(500, "boom")) as server, PoolWriter(tmp_path / "p.jsonl") as writer,
          pytest.raises(UserError, match="stopped answering: HTTP 500")):
        generate_vlm_pool(writer, session_for(server), SETTINGS, target=5, max_attempts=50)
    log = read_records(default_log_path(tmp_path / "p.jsonl"))
    assert [r["reason"] for r in log] == ["request_failed"] * 3


def test_attempt_budget_caps_a_run(tmp_path):
    with FakeOpenAIServer(reply("garbage")) as server, PoolWriter(tmp_path / "p.jsonl") as writer:
        stats = generate_vlm_pool(writer, session_for(server), SETTINGS, target=5, max_attempts=4)
    assert (stats.attempts, stats.accepted, stats.rejected["no_config"]) == (4, 0, 4)
    assert server.count == 4


def test_resume_refuses_other_settings(tmp_path):
    with FakeOpenAIServer(levels_by_request) as server:
        with PoolWriter(tmp_path / "p.jsonl") as writer:
            generate_vlm_pool(writer, session_for(server), SETTINGS, target=1, max_attempts=3)
        other = VlmGenerationSettings(variant="naive", example=template())
        with (
            PoolWriter(tmp_path / "p.jsonl") as writer,
            pytest.raises(UserError, match="made with variant='variation'"),
        ):
            generate_vlm_pool(writer, session_for(server), other, target=2, max_attempts=3)


def test_concurrent_run_reaches_the_target_without_duplicates(tmp_path):
    with (FakeOpenAIServer(lambda n, b: Answer(text=level_reply_text(n), delay_s=0.05)) as server,
          PoolWriter(tmp_path / "p.jsonl") as writer):
        generate_vlm_pool(writer, session_for(server, concurrency=3), SETTINGS, target=5, max_attempts=50)
    log = read_records(default_log_path(tmp_path / "p.jsonl"))
    attempts = [r["attempt"] for r in log]
    assert sorted(attempts) == list(range(len(attempts)))
    assert 5 <= len(load_pool(tmp_path / "p.jsonl")) <= 7
    assert server.max_in_flight <= 3


def test_holes_left_by_a_killed_concurrent_run_are_filled_first(tmp_path):
    pool = tmp_path / "p.jsonl"
    with FakeOpenAIServer(levels_by_request) as server:
        with PoolWriter(pool) as writer:
            generate_vlm_pool(writer, session_for(server), SETTINGS, target=4, max_attempts=10)
        log_path = default_log_path(pool)
        lines = log_path.read_text().splitlines(keepends=True)
        log_path.write_text("".join(lines[:2] + lines[3:]))  # attempt 2 never finished
        pool.write_text(
            "".join(line for line in pool.read_text().splitlines(keepends=True) if '"attempt":2,' not in line)
        )
        before = server.count
        with PoolWriter(pool) as writer:
            generate_vlm_pool(writer, session_for(server), SETTINGS, target=4, max_attempts=10)
        assert server.requests[before]["seed"] == attempt_seed(SETTINGS.seed, 2)
    assert sorted(r["attempt"] for r in read_records(default_log_path(pool))) == [0, 1, 2, 3]


def test_sampled_generators_write_the_same_format(tmp_path):
    calls = []

    def stand_in_sampler(name: str, seed: int, n: int, start: int) -> list[Level]:
        # a deterministic stream whose level 2 repeats level 1
        calls.append((start, n))
        xs = [100 + seed + (i if i != 2 else 1) for i in range(start, start + n)]
        return [template().replace(balls=((float(x), 120.0, 20.0),)) for x in xs]

    pool = tmp_path / "r.jsonl"
    with PoolWriter(pool, durable=False) as writer:
        stats = generate_sampled_pool(writer, "random", seed=5, target=4, sampler=stand_in_sampler)
    assert (stats.accepted, stats.rejected) == (4, {"duplicate": 1})
    assert calls == [(0, 4), (4, 1)]
    records = read_records(pool)
    assert {r["generator"] for r in records} == {"random"} and [r["attempt"] for r in records] == [0, 1, 3, 4]
    with PoolWriter(pool, durable=False) as writer:  # grow it: only the levels after the log's are asked for
        stats = generate_sampled_pool(writer, "random", seed=5, target=6, sampler=stand_in_sampler)
    assert calls[2:] == [(5, 2)] and stats.accepted == 6 and stats.attempts == 7


def _cli(*args: str, **kwargs) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO / "src"))
    return subprocess.Popen([sys.executable, "-m", "vsfl.cli", *args], cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kwargs)  # fmt: skip


@pytest.mark.slow
def test_killed_cli_run_resumes_with_nothing_lost_or_duplicated(tmp_path):
    pool = tmp_path / "pool.jsonl"
    log = default_log_path(pool)
    gate = threading.Event()

    def behaviour(number: int, body: dict) -> Answer:
        return Answer(text=level_reply_text(number), wait_for=gate if number == 3 else None)

    with FakeOpenAIServer(behaviour) as server:
        args = ["generate", "--base-url", server.base_url, "--model", "fake-model", "--api-key-env", "",
                "--template", "variation", "-n", "6", "-o", str(pool), "--concurrency", "1"]  # fmt: skip
        first = _cli(*args)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and (not log.exists() or log.read_text().count("\n") < 3):
            time.sleep(0.1)
        first.kill()
        first.communicate()
        gate.set()
        before = log.read_text()
        assert before.count("\n") == 3
        second = _cli(*args)
        out, err = second.communicate(timeout=120)
    assert second.returncode == 0, err
    assert "accepted: 6 / 6 wanted  (+3 this run)" in out
    after = log.read_text()
    assert after.startswith(before)  # nothing written before was touched
    records = read_records(log)
    assert [r["attempt"] for r in records] == [0, 1, 2, 3, 4, 5]
    hashes = [r["level_hash"] for r in read_records(pool)]
    assert len(hashes) == len(set(hashes)) == 6


def test_cli_dead_server_is_one_line_and_exit_2(tmp_path):
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    proc = _cli("generate", "--base-url", f"http://127.0.0.1:{port}/v1", "--model", "m", "-n", "1",
                "-o", str(tmp_path / "p.jsonl"))  # fmt: skip
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2
    assert (
        err.strip() == f"vsfl: error: cannot reach the model server at http://127.0.0.1:{port}/v1: connection refused"
    )


def test_cli_summary_lists_rejections_and_exits_1_when_short(tmp_path):
    from vsfl.cli import app

    with FakeOpenAIServer(reply("garbled ]]}", prompt_tokens=10, completion_tokens=3)) as server:
        result = CliRunner().invoke(app, ["generate", "--base-url", server.base_url, "--model", "fake-model",
                                          "--api-key-env", "", "-n", "2", "--max-attempts", "3",
                                          "-o", str(tmp_path / "p.jsonl")])  # fmt: skip
    assert result.exit_code == 1, result.output
    assert "accepted: 0 / 2 wanted" in result.output
    assert "rejected: 3  (no_config 3)" in result.output
    assert "tokens: 30 in, 9 out" in result.output
    assert "cost: $0.0000 + unknown for 3 attempts" in result.output


def test_cli_bad_generator_name(tmp_path):
    from vsfl.cli import app

    result = CliRunner().invoke(app, ["generate", "--generator", "magic", "-o", str(tmp_path / "p.jsonl")])
    assert isinstance(result.exception, UserError) and "unknown generator 'magic'" in str(result.exception)


def test_cli_random_generator_pool(tmp_path):
    pytest.importorskip("vsfl.generators.registry")
    from vsfl.cli import app

    pool = tmp_path / "random.jsonl"
    result = CliRunner().invoke(app, ["generate", "--generator", "random", "-n", "5", "--seed", "1", "-o", str(pool)])
    assert result.exit_code == 0, result.output
    levels = load_pool(pool)
    assert len(levels) == 5 and len({lv.stable_hash() for lv in levels}) == 5
    assert {r["generator"] for r in read_records(pool)} == {"random"}


def test_cli_rerun_of_a_full_pool_makes_no_request(tmp_path):
    from vsfl.cli import app

    pool = str(tmp_path / "p.jsonl")
    with FakeOpenAIServer(levels_by_request) as server:
        args = ["generate", "--base-url", server.base_url, "--model", "fake-model", "--api-key-env", "", "-n", "3",
                "--concurrency", "1", "-o", pool]  # fmt: skip
        assert CliRunner().invoke(app, args).exit_code == 0
        requests = server.count
        again = CliRunner().invoke(app, args)
    assert again.exit_code == 0 and server.count == requests == 3
    assert "accepted: 3 / 3 wanted  (+0 this run)" in again.output


# ------------------------------------------------------------------ one writer per pool
HOLD_POOL = """
import sys
from vsfl.generators.vlm.pool import PoolWriter
with PoolWriter(sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else None):
    print("locked", flush=True)
    sys.stdin.read()
"""


def _pool_holder(*paths: Path) -> subprocess.Popen:
    """Another process with a `PoolWriter` open on `paths` (pool[, log]) until its stdin closes."""
    env = dict(os.environ, PYTHONPATH=str(REPO / "src"))
    holder = subprocess.Popen([sys.executable, "-c", HOLD_POOL, *map(str, paths)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True, env=env)  # fmt: skip
    assert holder.stdout.readline().strip() == "locked"
    return holder


def _refusal(path: Path, pid: int, what: str) -> str:
    return (f"{path}: another writer (pid {pid}) is writing this {what}; "
            f"wait for it to finish or write to another {what}")  # fmt: skip


def test_a_second_writer_of_a_pool_or_log_is_refused_naming_the_first_ones_pid(tmp_path):
    pool = tmp_path / "p.jsonl"
    holder = _pool_holder(pool)
    try:
        with pytest.raises(UserError) as info:
            PoolWriter(pool)
        assert str(info.value) == _refusal(pool, holder.pid, "pool")
        other_pool = tmp_path / "q.jsonl"
        with pytest.raises(UserError) as info:  # another pool, but the same log
            PoolWriter(other_pool, default_log_path(pool))
        assert str(info.value) == _refusal(default_log_path(pool), holder.pid, "log")
        assert not other_pool.exists()  # refused before touching anything
        proc = _cli("generate", "--base-url", "http://127.0.0.1:9/v1", "--model", "m", "-n", "40", "-o", str(pool))
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 2 and out == ""
        assert err == f"vsfl: error: {_refusal(pool, holder.pid, 'pool')}\n"
    finally:
        holder.stdin.close()
        holder.wait(timeout=60)
    with PoolWriter(pool) as writer:  # the holder is gone: the pool is free again
        assert writer.accepted == 0


@pytest.mark.slow
def test_two_generate_runs_on_one_pool_the_second_is_refused(tmp_path):
    pool = tmp_path / "pool.jsonl"
    log = default_log_path(pool)
    gate = threading.Event()

    def behaviour(number: int, body: dict) -> Answer:
        return Answer(text=level_reply_text(number), wait_for=gate if number == 2 else None)

    with FakeOpenAIServer(behaviour) as server:
        args = ["generate", "--base-url", server.base_url, "--model", "fake-model", "--api-key-env", "",
                "--template", "variation", "-n", "8", "-o", str(pool), "--concurrency", "1"]  # fmt: skip
        first = _cli(*args)
        try:
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and server.count < 3:  # the first run holds request 2
                time.sleep(0.1)
            assert server.count == 3
            second = _cli(*args)
            out, err = second.communicate(timeout=120)
            assert second.returncode == 2 and out == ""
            assert err == f"vsfl: error: {_refusal(pool, first.pid, 'pool')}\n"
            assert server.count == 3  # the second run sent nothing
        finally:
            gate.set()
        out, err = first.communicate(timeout=120)
    assert first.returncode == 0, err
    attempts = [r["attempt"] for r in read_records(log)]
    assert attempts == list(range(8))
    hashes = [r["level_hash"] for r in read_records(pool)]
    assert len(hashes) == len(set(hashes)) == 8


# ------------------------------------------------------------------ credentials in --base-url
def _secret_url(port: int) -> str:
    return f"http://user:SECRET@127.0.0.1:{port}/v1?api_key=SECRET&token=SECRET"


def _shown_url(port: int) -> str:
    return f"http://***@127.0.0.1:{port}/v1?api_key=***&token=***"


def _assert_no_secret_in(folder: Path, *texts: str) -> None:
    for text in texts:
        assert "SECRET" not in text, text
    files = [path for path in folder.rglob("*") if path.is_file()]
    assert files
    for path in files:
        assert b"SECRET" not in path.read_bytes(), path


def test_credentials_in_the_base_url_are_in_no_record_and_no_output(tmp_path):
    pool = tmp_path / "p.jsonl"
    with FakeOpenAIServer(levels_by_request) as server:
        proc = _cli("generate", "--base-url", _secret_url(server.port), "--model", "fake-model", "--api-key-env", "",
                    "--template", "variation", "-n", "3", "-o", str(pool), "--concurrency", "1")  # fmt: skip
        out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert "accepted: 3 / 3 wanted" in out
    # the requests went to the real URL, credentials included (userinfo as HTTP basic auth) ...
    assert server.paths == ["/v1/chat/completions?api_key=SECRET&token=SECRET"] * 3
    assert server.authorizations == ["Basic " + base64.b64encode(b"user:SECRET").decode()] * 3
    # ... and what was stored and shown is the redacted one
    records = read_records(default_log_path(pool)) + read_records(pool)
    assert {r["base_url"] for r in records} == {_shown_url(server.port)}
    _assert_no_secret_in(tmp_path, out, err)


def test_credentials_in_the_base_url_are_not_in_error_messages(tmp_path):
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    dead = _cli("generate", "--base-url", _secret_url(port), "--model", "m", "-n", "1", "-o", str(tmp_path / "d.jsonl"))
    _, err = dead.communicate(timeout=120)
    assert dead.returncode == 2
    assert err == f"vsfl: error: cannot reach the model server at {_shown_url(port)}: connection refused\n"
    # a server that keeps failing, echoing the key in its error body
    pool = tmp_path / "p.jsonl"
    with FakeOpenAIServer(error(500, "no such key: SECRET")) as server:
        failing = _cli("generate", "--base-url", _secret_url(server.port), "--model", "fake-model", "--api-key-env", "",
                       "--max-retries", "0", "-n", "2", "-o", str(pool))  # fmt: skip
        out, err = failing.communicate(timeout=120)
    assert failing.returncode == 2
    assert err == (f"vsfl: error: the model server at {_shown_url(server.port)} stopped answering: "
                   "HTTP 500: no such key: *** (gave up after 1 tries)\n")  # fmt: skip
    log = read_records(default_log_path(pool))
    assert [r["reason"] for r in log] == ["request_failed"] * 3
    assert log[0]["detail"] == "HTTP 500: no such key: *** (gave up after 1 tries)"
    _assert_no_secret_in(tmp_path, out, err)
