"""The VLM evaluator (§5.4) through real HTTP: scores, retries of unparsed replies, resume, histogram."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner
from vlm_http_server import Answer, FakeOpenAIServer

from vsfl.errors import UserError
from vsfl.game.builtin import template
from vsfl.generators.vlm.client import ChatClient, Endpoint
from vsfl.generators.vlm.evaluate import (
    EVALUATOR_TEMPERATURE,
    plot_score_histogram,
    read_scores,
    score_levels,
    score_summary,
)
from vsfl.generators.vlm.pool import PoolWriter, read_records
from vsfl.generators.vlm.session import ModelSession


def levels(n: int):
    return [template().replace(balls=((130.0 + 10 * i, 120.0, 20.0),)) for i in range(n)]


def session_for(server: FakeOpenAIServer) -> ModelSession:
    endpoint = Endpoint(base_url=server.base_url, model="judge", api_key_env=None, max_retries=0, concurrency=2,
                        backoff_initial_s=0.01)  # fmt: skip
    return ModelSession(ChatClient(endpoint), endpoint, server.base_url, embedded=False)


def score_by_ball_x(number: int, body: dict) -> Answer:
    """Score = the ball's x / 10 (read back from the prompt); a garbled reply for x = 150 the first time."""
    text = body["messages"][0]["content"]
    x = int(text.split('"ball": [[', 1)[1].split(",", 1)[0])
    if x == 150 and not any('"ball": [[150,' in r["messages"][0]["content"] for r in score_by_ball_x.seen):
        score_by_ball_x.seen.append(body)
        return Answer(text="I like it a lot")
    score_by_ball_x.seen.append(body)
    return Answer(text=f"<think>t</think><evaluation>ok</evaluation><score>{x // 10}</score>")


def test_scores_retry_and_resume(tmp_path):
    score_by_ball_x.seen = []
    path = tmp_path / "s.scores.jsonl"
    with FakeOpenAIServer(score_by_ball_x) as server:
        scores = score_levels(levels(4), session_for(server), path)
        assert server.count == 5  # 4 levels + 1 retry of the garbled reply
        assert server.requests[0]["temperature"] == EVALUATOR_TEMPERATURE == 0.4
        again = score_levels(levels(4), session_for(server), path)
        assert server.count == 5  # resumed: nothing left to score
    by_x = {lv.balls[0][0]: scores[lv.stable_hash()] for lv in levels(4)}
    assert by_x == {130.0: 13, 140.0: 14, 150.0: 15, 160.0: 16}
    assert again == scores == read_scores(path)
    records = read_records(path)
    assert sorted(r["status"] for r in records) == ["rejected", "scored", "scored", "scored", "scored"]
    rejected = next(r for r in records if r["status"] == "rejected")
    assert rejected["reason"] == "no_score" and rejected["raw_reply"] == "I like it a lot"


def test_a_level_that_never_parses_stops_after_its_tries(tmp_path):
    with FakeOpenAIServer(lambda n, b: Answer(text="no idea")) as server:
        scores = score_levels(levels(1), session_for(server), tmp_path / "s.jsonl", max_tries_per_level=2)
        assert scores == {} and server.count == 2
        score_levels(levels(1), session_for(server), tmp_path / "s.jsonl", max_tries_per_level=2)
        assert server.count == 2  # its tries are spent, also across runs


def test_score_summary_hand_computed():
    summary = score_summary([80, 85, 90, 95])
    assert summary["count"] == 4 and summary["mean"] == 87.5
    assert summary["std"] == pytest.approx(5.5901699)  # population std of 80, 85, 90, 95
    assert (summary["min"], summary["max"], summary["share_80_90"]) == (80, 95, 0.75)
    assert score_summary([]) == {"count": 0}


def test_histogram_png(tmp_path):
    path = plot_score_histogram([80, 82, 85, 88, 90, 55], tmp_path / "h.png", model="judge")
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000


def test_score_cli(tmp_path):
    from vsfl.cli import app

    pool = tmp_path / "p.jsonl"
    with PoolWriter(pool, durable=False) as writer:
        for i, level in enumerate(levels(3)):
            writer.add({"attempt": i, "generator": "test", "status": "accepted", "level": level.to_dict(),
                        "level_hash": level.stable_hash()})  # fmt: skip
    answer = json.dumps({"think": "t", "evaluation": "e", "score": 84})
    with FakeOpenAIServer(lambda n, b: Answer(text=answer)) as server:
        result = CliRunner().invoke(app, ["score", str(pool), "--base-url", server.base_url, "--model", "judge",
                                          "--api-key-env", "", "--structured", "openai"])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "3 of 3 levels scored" in result.output
    assert "score mean 84.0, std 0.0, min 84, max 84, share in [80, 90] 100%" in result.output
    assert (tmp_path / "p.scores.png").is_file()
    assert server.requests[0]["response_format"]["json_schema"]["name"] == "evaluation"


def test_score_cli_keeps_credentials_in_the_base_url_out_of_records_and_output(tmp_path):
    from vsfl.cli import app

    pool = tmp_path / "p.jsonl"
    with PoolWriter(pool, durable=False) as writer:
        level = levels(1)[0]
        writer.add({"attempt": 0, "generator": "test", "status": "accepted", "level": level.to_dict(),
                    "level_hash": level.stable_hash()})  # fmt: skip
    with FakeOpenAIServer(lambda n, b: Answer(text="<score>70</score>")) as server:
        url = f"http://judge:SECRET@127.0.0.1:{server.port}/v1?key=SECRET"
        result = CliRunner().invoke(app, ["score", str(pool), "--base-url", url, "--model", "judge",
                                          "--api-key-env", ""])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert server.paths == ["/v1/chat/completions?key=SECRET"]  # the real URL was used
    (record,) = read_records(tmp_path / "p.scores.jsonl")
    assert record["base_url"] == f"http://***@127.0.0.1:{server.port}/v1?key=***"
    assert "SECRET" not in result.output
    assert not [p for p in tmp_path.iterdir() if p.is_file() and b"SECRET" in p.read_bytes()]


HOLD_LOCK = """
import sys
from vsfl.generators.vlm.pool import FileLock
lock = FileLock(sys.argv[1], "scores file")
print("locked", flush=True)
sys.stdin.read()
"""


def test_a_scores_file_has_one_writer(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    path = tmp_path / "s.scores.jsonl"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1] / "src"))
    holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(path)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True, env=env)  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "locked"
        with FakeOpenAIServer(score_by_ball_x) as server, pytest.raises(UserError) as info:
            score_levels(levels(2), session_for(server), path)
        assert str(info.value) == (f"{path}: another writer (pid {holder.pid}) is writing this scores file; "
                                   "wait for it to finish or write to another scores file")  # fmt: skip
        assert server.count == 0 and not path.exists()
    finally:
        holder.stdin.close()
        holder.wait(timeout=60)
    score_by_ball_x.seen = []
    with FakeOpenAIServer(score_by_ball_x) as server:
        assert len(score_levels(levels(2), session_for(server), path)) == 2  # free again
