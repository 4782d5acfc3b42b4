"""The OpenAI-compatible client through real HTTP on loopback: retries, dialects, images, cost."""

from __future__ import annotations

import random
import socket
import threading

import pytest
from PIL import Image
from vlm_http_server import Answer, FakeOpenAIServer, error, reply

from vsfl.errors import UserError
from vsfl.game.builtin import template
from vsfl.generators.vlm.client import (
    GPT_4_1_PRICING,
    ChatClient,
    Endpoint,
    Pricing,
    RequestFailed,
    backoff_delay,
    default_pricing,
)
from vsfl.generators.vlm.prompts import build_generator_prompt
from vsfl.generators.vlm.schemas import generator_reply_schema

MESSAGES = [{"role": "user", "content": "make a level"}]


def endpoint(server: FakeOpenAIServer, **changes) -> Endpoint:
    settings = dict(base_url=server.base_url, model="fake-model", api_key_env=None, timeout_s=5.0, max_retries=3,
                    backoff_initial_s=0.01, backoff_max_s=0.05)  # fmt: skip
    settings.update(changes)
    return Endpoint(**settings)


def test_reply_usage_and_cost():
    with FakeOpenAIServer(reply("hello", prompt_tokens=1000, completion_tokens=500)) as server:
        client = ChatClient(endpoint(server, pricing=Pricing(2.0, 8.0)))
        result = client.complete(MESSAGES, temperature=1.0, max_tokens=50, seed=7)
    assert result.text == "hello" and result.finish_reason == "stop" and result.attempts == 1
    assert (result.prompt_tokens, result.completion_tokens, result.usage_reported) == (1000, 500, True)
    assert result.cost_usd == pytest.approx(1000 * 2.0 / 1e6 + 500 * 8.0 / 1e6)  # 0.006 US$
    body = server.requests[0]
    assert (body["model"], body["temperature"], body["max_tokens"], body["seed"]) == ("fake-model", 1.0, 50, 7)
    assert "response_format" not in body and "grammar" not in body


def test_unknown_price_gives_unknown_cost():
    with FakeOpenAIServer(reply("x")) as server:
        result = ChatClient(endpoint(server)).complete(MESSAGES, temperature=1.0)
    assert result.cost_usd is None


def test_known_prices():
    assert default_pricing("gpt-4.1-2025-04-14") == GPT_4_1_PRICING == Pricing(2.0, 8.0)
    assert default_pricing("gpt-4.1-mini-2025-04-14") == Pricing(0.4, 1.6)
    assert default_pricing("llama3").known is False


def test_rate_limit_is_retried():
    with FakeOpenAIServer(reply("done")) as server:
        server.queue(error(429, "slow down", {"Retry-After": "0"}), error(429, "slow down"))
        result = ChatClient(endpoint(server)).complete(MESSAGES, temperature=1.0)
    assert result.text == "done" and result.attempts == 3 and server.count == 3


def test_server_errors_are_retried():
    with FakeOpenAIServer(reply("done")) as server:
        server.queue(error(500), error(503), error(502))
        result = ChatClient(endpoint(server)).complete(MESSAGES, temperature=1.0)
    assert result.attempts == 4


def test_timeout_is_retried():
    with FakeOpenAIServer(reply("done")) as server:
        server.queue(lambda n, body: Answer(text="late", delay_s=2.0))
        result = ChatClient(endpoint(server, timeout_s=0.5)).complete(MESSAGES, temperature=1.0)
    assert result.text == "done" and result.attempts == 2


def test_retries_run_out_with_a_one_line_error():
    with FakeOpenAIServer(error(503, "overloaded\nplease wait")) as server, pytest.raises(RequestFailed) as caught:
        ChatClient(endpoint(server, max_retries=2)).complete(MESSAGES, temperature=1.0)
    assert str(caught.value) == "HTTP 503: overloaded please wait (gave up after 3 tries)"
    assert caught.value.attempts == 3 and server.count == 3


def test_client_errors_are_not_retried():
    with FakeOpenAIServer(error(401, "bad key")) as server, pytest.raises(UserError, match="answered HTTP 401: bad key"):
        ChatClient(endpoint(server)).complete(MESSAGES, temperature=1.0)
    assert server.count == 1


def test_backoff_is_exponential_with_jitter():
    rng = random.Random(0)
    for retry in range(8):
        ceiling = min(3.0, 0.5 * 2**retry)
        delay = backoff_delay(retry, 0.5, 3.0, rng)
        assert ceiling / 2 <= delay <= ceiling
    assert backoff_delay(2, 1.0, 60.0, random.Random(5)) == backoff_delay(2, 1.0, 60.0, random.Random(5))


def test_backoff_waits_are_slept():
    slept = []
    with FakeOpenAIServer(reply("ok")) as server:
        server.queue(error(500), error(500))
        client = ChatClient(endpoint(server, backoff_initial_s=1.0, backoff_max_s=60.0), sleep=slept.append)
        client.complete(MESSAGES, temperature=1.0)
    assert len(slept) == 2
    assert 0.5 <= slept[0] <= 1.0 and 1.0 <= slept[1] <= 2.0


def test_retry_after_header_is_honoured():
    slept = []
    with FakeOpenAIServer(reply("ok")) as server:
        server.queue(error(429, headers={"Retry-After": "7"}))
        client = ChatClient(endpoint(server, backoff_initial_s=0.01, backoff_max_s=60.0), sleep=slept.append)
        client.complete(MESSAGES, temperature=1.0)
    assert slept == [7.0]


SCHEMA = generator_reply_schema(think=True)


@pytest.mark.parametrize(
    ("dialect", "check"),
    [
        ("openai", lambda body: body["response_format"] == {
            "type": "json_schema", "json_schema": {"name": "new_game", "schema": SCHEMA, "strict": False}}),
        ("llama-cpp", lambda body: body["response_format"] == {"type": "json_object", "schema": SCHEMA}),
        ("gbnf", lambda body: body["grammar"].startswith("root ::= ") and "response_format" not in body),
        ("none", lambda body: "response_format" not in body and "grammar" not in body),
    ],
)  # fmt: skip
def test_structured_output_dialects(dialect, check):
    with FakeOpenAIServer(reply("{}")) as server:
        ChatClient(endpoint(server, structured=dialect)).complete(
            MESSAGES, temperature=1.0, schema=SCHEMA, schema_name="new_game"
        )
    assert check(server.requests[0])


def test_sampling_fields_are_sent():
    with FakeOpenAIServer(reply("{}")) as server:
        ChatClient(endpoint(server, sampling={"top_k": 100, "min_p": 0.0})).complete(MESSAGES, temperature=1.0)
    assert server.requests[0]["top_k"] == 100 and server.requests[0]["min_p"] == 0.0


def test_images_go_only_to_seeing_models():
    picture = Image.new("RGB", (30, 30), (255, 0, 0))
    prompt = build_generator_prompt(
        "variation-visual", template(), vision=True, json_reply=False, example_image=picture
    )
    with FakeOpenAIServer(reply("x")) as server:
        ChatClient(endpoint(server, vision=True)).complete(prompt.messages, temperature=1.0)
        with pytest.raises(ValueError, match="declared text-only"):
            ChatClient(endpoint(server, vision=False)).complete(prompt.messages, temperature=1.0)
    assert server.count == 1
    parts = server.requests[0]["messages"][0]["content"]
    assert parts[1]["type"] == "image_url" and parts[1]["image_url"]["url"].startswith("data:image/png;base64,")


def test_concurrency_is_bounded():
    with FakeOpenAIServer(lambda n, body: Answer(text="x", delay_s=0.2)) as server:
        client = ChatClient(endpoint(server, concurrency=2))
        threads = [threading.Thread(target=client.complete, args=(MESSAGES,), kwargs={"temperature": 1.0})
                   for _ in range(6)]  # fmt: skip
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    assert server.count == 6 and server.max_in_flight == 2


def _closed_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_dead_server_is_a_clear_one_line_error():
    dead = Endpoint(base_url=f"http://127.0.0.1:{_closed_port()}/v1", model="m", api_key_env=None)
    with pytest.raises(UserError) as caught:
        ChatClient(dead).check_reachable()
    assert str(caught.value) == f"cannot reach the model server at {dead.base_url}: connection refused"


def test_dead_server_requests_fail_after_retries():
    dead = Endpoint(base_url=f"http://127.0.0.1:{_closed_port()}/v1", model="m", api_key_env=None, max_retries=1,
                    backoff_initial_s=0.01)  # fmt: skip
    with pytest.raises(RequestFailed) as caught:
        ChatClient(dead).complete(MESSAGES, temperature=1.0)
    assert caught.value.connection and "connection refused" in str(caught.value)


def test_openai_without_a_key_is_refused(monkeypatch):
    monkeypatch.delenv("VSFL_TEST_NO_KEY", raising=False)
    with pytest.raises(UserError, match="set the environment variable VSFL_TEST_NO_KEY"):
        ChatClient(Endpoint(base_url="https://api.openai.com/v1", model="gpt-4.1", api_key_env="VSFL_TEST_NO_KEY"))


def test_api_key_comes_from_the_named_variable(monkeypatch):
    monkeypatch.setenv("VSFL_TEST_KEY", "sk-test-123")
    with FakeOpenAIServer(reply("x")) as server:
        ChatClient(endpoint(server, api_key_env="VSFL_TEST_KEY")).complete(MESSAGES, temperature=1.0)
    assert server.authorizations == ["Bearer sk-test-123"]


def test_bad_endpoint_settings_are_user_errors():
    with pytest.raises(UserError, match="unknown structured-output dialect"):
        Endpoint(base_url="http://x/v1", model="m", structured="xml")
    with pytest.raises(UserError, match="concurrency must be >= 1"):
        Endpoint(base_url="http://x/v1", model="m", concurrency=0)
