"""Keeping credentials written into a ``--base-url`` out of everything vsfl stores or shows.

A key can ride in a URL two ways: as userinfo (``http://user:KEY@host/v1``) or as a query or
fragment parameter (``?api_key=KEY``, ``&token=KEY``, ``#access_token=KEY``). `redact_url` is
the form vsfl stores (pool, log and score records) and shows (errors, progress, summaries): the
userinfo becomes ``***`` and the value of every parameter whose name looks secret
(`SECRET_PARAMETER`) becomes ``***``; the rest of the URL is kept as written. The request itself
still goes to the real URL. `scrub` applies the same to any text (a server's error message may
echo the URL or the key).
"""

from __future__ import annotations

import re
from urllib.parse import unquote_plus

REDACTED = "***"

SECRET_PARAMETER = re.compile(
    r"key|token|secret|pass|pwd|auth|credential|signature|session|cookie|^sig$|^code$|^jwt$", re.IGNORECASE
)
"""A query or fragment parameter whose (percent-decoded) name matches this holds a secret:
api_key, key, apikey, x-api-key, token, access_token, secret, client_secret, password, passwd,
pwd, auth, credentials, signature, sig, session_id, code, jwt, ..."""

_USERINFO = re.compile(r"^((?:[A-Za-z][A-Za-z0-9+.-]*:)?//)([^/?#]*)@")
_PARAMETER = re.compile(r"(?<=[?&;#])([^=&;#]*)=([^&;#]*)")
_SHORTEST_SCRUBBED = 4
"""`scrub` replaces secrets at least this long wherever they appear (shorter ones only in the
URL itself, so that text is not mangled)."""


def _is_secret(name: str) -> bool:
    return bool(SECRET_PARAMETER.search(unquote_plus(name)))


def redact_url(url: str | None) -> str | None:
    """`url` with its userinfo and secret-looking parameter values replaced by ``***``:
    ``http://user:KEY@host/v1?api_key=KEY&x=1`` -> ``http://***@host/v1?api_key=***&x=1``."""
    if url is None:
        return None
    url = _USERINFO.sub(rf"\g<1>{REDACTED}@", url, count=1)

    def value(match: re.Match[str]) -> str:
        return f"{match.group(1)}={REDACTED}" if _is_secret(match.group(1)) else match.group(0)

    return _PARAMETER.sub(value, url)


def url_secrets(url: str | None) -> list[str]:
    """The secret parts of `url` (userinfo, user, password, secret parameter values), raw and
    percent-decoded, longest first."""
    if not url:
        return []
    found: set[str] = set()
    match = _USERINFO.match(url)
    if match:
        userinfo = match.group(2)
        found.update((userinfo, *userinfo.split(":", 1)))
    for name, value in _PARAMETER.findall(url):
        if _is_secret(name):
            found.add(value)
    found.update({unquote_plus(s) for s in found})
    return sorted((s for s in found if s), key=len, reverse=True)


def scrub(text: str, url: str | None) -> str:
    """`text` with `url` shown as `redact_url` shows it and every secret of the URL (at least
    `_SHORTEST_SCRUBBED` characters long) replaced by ``***``."""
    if not url:
        return text
    text = text.replace(url, redact_url(url) or "")
    for secret in url_secrets(url):
        if len(secret) >= _SHORTEST_SCRUBBED:
            text = text.replace(secret, REDACTED)
    return text
