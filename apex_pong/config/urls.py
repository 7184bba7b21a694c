"""Redis URLs as the settings read them: checked strictly, shown without their password, saved
without it (the password comes from ``REDIS_PASSWORD`` when a run starts)."""

from __future__ import annotations

import re

__all__ = ["SCHEMES", "check_redis_url", "redact_url", "redis_db", "strip_password"]

SCHEMES = ("redis://", "rediss://", "unix://")


def redact_url(url: str) -> str:
    """``url`` with any password replaced by ``***`` (for messages: a password is never printed)."""
    scheme, sep, rest = url.partition("://")
    if not sep:
        return url
    auth, at, host = rest.rpartition("@")
    if at and ":" in auth:
        auth = auth.split(":", 1)[0] + ":***"
    elif at and auth:
        auth = "***"
    text = f"{scheme}://{auth}{at}{host}"
    if "password=" in text:  # unix://PATH?password=...
        text = re.sub(r"password=[^&]*", "password=***", text)
    return text


def strip_password(url: str) -> str:
    """``url`` without its password (``redis://:PW@HOST:PORT/DB`` -> ``redis://HOST:PORT/DB``; a
    user name is kept, a ``password=`` query parameter dropped): what a run saves, so that no file
    nor record holds the secret. The password then comes from ``REDIS_PASSWORD`` at run time."""
    scheme, sep, rest = url.partition("://")
    if not sep:
        return url
    auth, at, host = rest.rpartition("@")
    if at:
        user = auth.split(":", 1)[0]
        rest = f"{user}@{host}" if user else host
    text = f"{scheme}://{rest}"
    if "password=" in text:
        text = re.sub(r"[?&]password=[^&]*", "", text)
        if "?" not in text and "&" in text:
            text = text.replace("&", "?", 1)
    return text


def check_redis_url(url: object) -> str:
    """``url`` if it names a Redis server and database, else ValueError naming the value.

    Read strictly (redis-py ignores a path it cannot read as a number, so ``redis://HOST/abc``
    would write to database 0): ``redis://`` or ``rediss://`` with a host, a port in 1..65535
    (default 6379) and a database that is an integer >= 0 (the path ``/DB`` or ``?db=DB``,
    not both unless equal; default 0), or ``unix://PATH`` (``?db=DB``). The message shows the
    URL with its password as ``***``.
    """
    if not isinstance(url, str) or not url.startswith(SCHEMES):
        shown = redact_url(url) if isinstance(url, str) else url
        raise ValueError(
            f"redis_url={shown!r} is invalid; allowed: redis://HOST:PORT/DB, rediss://... or unix://PATH"
        )
    redis_db(url)
    return url


def redis_db(url: str) -> int:
    """The database number ``url`` names (0 when it names none); ValueError as
    :func:`check_redis_url` for a URL that names no valid database, port or host."""
    from urllib.parse import parse_qs, unquote, urlsplit

    shown = redact_url(url)
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError:
        raise ValueError(
            f"redis_url={shown!r} has an invalid port; allowed: an integer in 1..65535 (redis://HOST:PORT/DB)"
        ) from None
    given: list[str] = []
    if parts.scheme in ("redis", "rediss"):
        if not parts.hostname:
            raise ValueError(f"redis_url={shown!r} has no host; allowed: redis://HOST:PORT/DB")
        if port is not None and not 1 <= port <= 65535:
            raise ValueError(
                f"redis_url={shown!r} has port {port}; allowed: an integer in 1..65535 (redis://HOST:PORT/DB)"
            )
        path = unquote(parts.path)
        if path not in ("", "/"):
            given.append(path[1:])
    elif not unquote(parts.path).strip("/"):
        raise ValueError(f"redis_url={shown!r} has no socket path; allowed: unix://PATH")
    given += parse_qs(parts.query, keep_blank_values=True).get("db", [])
    if not given:
        return 0
    if len(set(given)) > 1:
        raise ValueError(
            f"redis_url={shown!r}: its database is given twice ({' and '.join(map(repr, given))}); "
            "allowed: one, as redis://HOST:PORT/DB or ?db=DB"
        )
    text = given[0]
    if not re.fullmatch(r"[0-9]+", text):
        raise ValueError(
            f"redis_url={shown!r} names database {text!r}; allowed: an integer >= 0 "
            "(redis://HOST:PORT/DB, default 0)"
        )
    return int(text)
