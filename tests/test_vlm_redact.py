"""`redact_url` and `scrub`: credentials written into a --base-url never stored or shown."""

from __future__ import annotations

import pytest

from vsfl.generators.vlm.redact import redact_url, scrub, url_secrets


@pytest.mark.parametrize(
    "url, shown",
    [
        ("https://api.openai.com/v1", "https://api.openai.com/v1"),
        ("http://user:KEY@host:8000/v1", "http://***@host:8000/v1"),
        ("http://KEY@host/v1", "http://***@host/v1"),
        ("http://user:p@ss@host/v1", "http://***@host/v1"),  # an unescaped @ in the password
        ("http://host/v1?api_key=KEY", "http://host/v1?api_key=***"),
        ("http://host/v1?key=KEY&model=m", "http://host/v1?key=***&model=m"),
        ("http://host/v1?api-version=2024&access_token=KEY", "http://host/v1?api-version=2024&access_token=***"),
        ("http://host/v1?Token=A;secret=B&password=C&pwd=D",
         "http://host/v1?Token=***;secret=***&password=***&pwd=***"),
        ("http://host/v1?client_secret=A&sig=B&x-api-key=C", "http://host/v1?client_secret=***&sig=***&x-api-key=***"),
        ("http://host/v1?api%5Fkey=KEY", "http://host/v1?api%5Fkey=***"),
        ("http://host/v1#access_token=KEY", "http://host/v1#access_token=***"),
        ("http://u:KEY@host/v1?auth=KEY&n=1", "http://***@host/v1?auth=***&n=1"),
        ("http://host/v1?password=", "http://host/v1?password=***"),
    ],
)
def test_redact_url(url, shown):
    assert redact_url(url) == shown


def test_redact_url_of_none_is_none():
    assert redact_url(None) is None


def test_scrub_removes_the_url_and_its_secrets_from_any_text():
    url = "http://user:hunter22@host/v1?api_key=sk-abcdef&n=1"
    assert set(url_secrets(url)) >= {"user:hunter22", "hunter22", "sk-abcdef"}
    text = f"cannot reach {url}: server said 'bad key sk-abcdef for hunter22'"
    assert scrub(text, url) == "cannot reach http://***@host/v1?api_key=***&n=1: server said 'bad key *** for ***'"
    assert scrub("a b c", None) == "a b c"
