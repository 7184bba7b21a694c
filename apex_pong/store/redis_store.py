"""The run's shared state in Redis (``--redis-url``): newest weights and an episode stream.

This module owns :class:`RedisStore`. A run with ``--redis-url redis://HOST:PORT/DB`` keeps, under
the prefix ``apex-pong:<run name>:``:

- ``weights``: a hash with ``version`` (an integer, the learner's update count) and ``data``
  (the online network's weights packed by :func:`apex_pong.replay.wire.pack_batch`: msgpack of
  plain numeric arrays, never pickle). Written by the trainer whenever the version changed since
  its last write (distributed: at its twice-a-second poll; sequential: with every checkpoint and
  at the end), only ever with a newer version; read by evaluators, dashboards or a restarted
  process with :meth:`RedisStore.latest_weights`.
- ``episodes``: a Redis stream, one entry per finished game with the fields of ``episodes.csv``
  (each value a msgpack scalar), capped at about ``max_episodes`` entries; read with
  :meth:`RedisStore.episodes` (or ``XRANGE`` / ``XREAD`` from any client: plots, dashboards).
- ``run``: a hash with the run's settings (msgpack of ``TrainConfig.to_dict()``) and its state.

A server with a password (``requirepass``, as the compose cluster's): the password comes from the
URL (``redis://:PASSWORD@HOST:PORT/DB``) or, when the URL has none, from ``REDIS_PASSWORD`` in
the environment. Messages show the URL with its password as ``***``.

- ``medium``: with ``--medium-sync shared``, a hash with the shared medium's clock: ``step`` (the
  medium step of the run's env steps) and ``speed`` (its speed), msgpack values, written by the
  medium's owner (the runner) with every chunk it counts (:mod:`apex_pong.apex.shared_medium`);
  read with :meth:`RedisStore.medium`.

Without ``--redis-url`` a run keeps the same records in its run directory (``episodes.csv``,
``checkpoint.pt``, ``config.toml``, ``medium.csv``).

Nothing read from Redis is unpickled: weights decode through
:func:`~apex_pong.replay.wire.unpack_batch` (numeric dtypes only, sizes checked) and episode
fields through msgpack.

Retries are redis-py's: the client reconnects and sends a command again after a dropped
connection with its own ``redis.retry.Retry`` and ``redis.backoff.ExponentialBackoff``, and the
store spaces its attempts during an outage by the same ``ExponentialBackoff`` (1 s, 2 s, ... 30 s).
What the store keeps of its own is what the library has no notion of: while Redis is away it
does not block the run, it warns once, counts, and keeps the episodes to send when Redis answers.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import msgpack
import numpy as np

from apex_pong.config.urls import check_redis_url, redact_url
from apex_pong.replay.wire import pack_batch, unpack_batch

__all__ = ["EPISODE_FIELDS", "RedisStore", "open_store"]

EPISODE_FIELDS = (
    "episode", "actor", "reward", "length", "env_steps", "learner_updates", "medium_speed", "medium_step",
    "wall_time_s",
)  # fmt: skip

# Write the weights only if the stored version is older (or absent): one round trip, atomic.
_SET_IF_NEWER = """
local current = redis.call('HGET', KEYS[1], 'version')
if current and tonumber(current) >= tonumber(ARGV[1]) then return 0 end
redis.call('HSET', KEYS[1], 'version', ARGV[1], 'data', ARGV[2])
return 1
"""


class RedisStore:
    """One run's records in Redis (see the module docstring).

    Args:
        url: ``redis://HOST:PORT/DB`` (or ``rediss://``, ``unix://``).
        run_name: the run directory's name: the key prefix is ``apex-pong:<run_name>:``.
        max_episodes: the episode stream is trimmed to about this many entries.
        timeout_s: socket timeouts of the connection.

    Raises ValueError when the URL is malformed or the server does not answer a PING, naming
    the URL (the CLI turns it into one line on stderr and exit status 2).
    """

    def __init__(self, url: str, run_name: str, max_episodes: int = 100_000, timeout_s: float = 5.0) -> None:
        import redis
        from redis.backoff import ExponentialBackoff
        from redis.retry import Retry

        check_redis_url(url)
        if not run_name or not isinstance(run_name, str):
            raise ValueError(f"run_name={run_name!r} is invalid; allowed: a non-empty string")
        if isinstance(max_episodes, bool) or not isinstance(max_episodes, int) or max_episodes < 1:
            raise ValueError(f"max_episodes={max_episodes!r} is out of range; allowed: an integer >= 1")
        self.url = url
        self.shown_url = redact_url(url)
        self.run_name = run_name
        self.prefix = f"apex-pong:{run_name}:"
        self.max_episodes = max_episodes
        # The password: the URL's (redis://:PASSWORD@HOST...) or else REDIS_PASSWORD's.
        extra: dict[str, Any] = {}
        env_password = os.environ.get("REDIS_PASSWORD")
        try:
            url_password = redis.connection.parse_url(url).get("password")
        except ValueError:  # malformed: from_url below says so, redacted
            url_password = None
        if env_password and url_password is None:
            extra["password"] = env_password
        # What no message may show: the URL as given and either password.
        self._secrets = tuple(filter(None, (url, url_password, env_password)))
        # redis-py's retries, for a connection that dropped (a restarted server, a pooled socket the
        # server closed): reconnect and send again after 50 and 100 ms, so a write while Redis is
        # down holds the run for about 0.15 s. Only on ConnectionError: a command that timed out
        # may have been applied (an episode twice in the stream), and a hung server would hold the
        # run for one timeout per retry; the outage schedule below tries again later instead.
        retry = Retry(ExponentialBackoff(cap=0.1, base=0.025), 2, (redis.ConnectionError,))
        try:
            self.client = redis.Redis.from_url(
                url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s, retry=retry, **extra
            )
            self.client.ping()
        except (redis.RedisError, OSError, ValueError) as exc:
            why = self.redact(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
            if isinstance(exc, redis.AuthenticationError) or "NOAUTH" in why or "WRONGPASS" in why:
                why += " (the password comes from the URL, redis://:PASSWORD@HOST:PORT/DB, or REDIS_PASSWORD)"
            raise ValueError(f"redis_url={self.shown_url!r} could not be reached: {why}") from None
        self._set_if_newer = self.client.register_script(_SET_IF_NEWER)
        self.weights_version = -1  # the newest version this process wrote
        # A Redis that goes away mid-run (see send_episode): failures counted, one warning per
        # outage, episodes kept (up to max_backlog) and sent when it answers again. Spaced by
        # redis-py's ExponentialBackoff (after the n-th failure: 1 s, 2 s, 4 s, ... 30 s), but not
        # a Retry loop: Retry.call_with_retry sleeps in the caller, and the caller is the training
        # loop; here a write is skipped, its episode kept, until the next attempt is due.
        self.errors = 0
        self.on_error: Callable[[], None] | None = None  # e.g. Metrics.store_error
        self.max_backlog = 100_000
        self.backlog_dropped = 0
        self._backlog: list[Mapping[str, Any]] = []
        self._outage = False
        self._outage_failures = 0
        self._retry_at = 0.0
        self._backoff = ExponentialBackoff(cap=30.0, base=0.5)

    def key(self, name: str) -> str:
        return self.prefix + name

    def redact(self, text: str) -> str:
        """``text`` (an error's message) with this store's URL shown as :attr:`shown_url` and its
        password (the URL's or REDIS_PASSWORD's) as ``***``: what every message of the store uses."""
        for secret in self._secrets:  # the URL first: it contains the URL's password
            text = text.replace(secret, self.shown_url if secret == self.url else "***")
        return text

    # ------------------------------------------------------------------ run
    def write_run(self, config: Mapping[str, Any] | None = None, **state: Any) -> None:
        """The run's settings (when given) and any state fields (``status``, ``env_steps``, ...)."""
        fields = {k: msgpack.packb(_plain(v), use_bin_type=True) for k, v in state.items()}
        if config is not None:
            fields["config"] = msgpack.packb(dict(config), use_bin_type=True)
        if fields:
            self.client.hset(self.key("run"), mapping=fields)

    def read_run(self) -> dict[str, Any]:
        """What :meth:`write_run` stored (an empty dict for an unknown run)."""
        raw = self.client.hgetall(self.key("run"))
        return {_decode_key(k): decode_value(v) for k, v in raw.items()}

    # ------------------------------------------------------------------ weights
    def publish_weights(self, version: int, weights: Mapping[str, np.ndarray]) -> bool:
        """Store ``weights`` as ``version`` unless Redis already holds that version or a newer one."""
        version = int(version)
        if version <= self.weights_version:
            return False
        written = bool(self._set_if_newer(keys=[self.key("weights")], args=[version, pack_batch(weights)]))
        self.weights_version = version
        return written

    def latest_weights(self) -> tuple[int, dict[str, np.ndarray]] | None:
        """``(version, weights)`` of the newest stored weights (read-only arrays), or None."""
        version, data = self.client.hmget(self.key("weights"), ["version", "data"])
        if version is None or data is None:
            return None
        return decode_weights(version, data)

    def offer_weights(self, version: int, get_weights: Callable[[], Mapping[str, np.ndarray]]) -> None:
        """:meth:`publish_weights` of ``get_weights()`` if ``version`` is newer than the last one
        this process wrote (weights are fetched only then); a Redis failure is only a warning."""
        if int(version) <= self.weights_version:
            return
        if self._outage and time.monotonic() < self._retry_at:
            return
        try:
            self.publish_weights(version, get_weights())
        except Exception as exc:  # Redis went away: the run goes on with its run directory
            self._failed(exc)
        else:
            self._recovered()

    def send_episode(self, row: Mapping[str, Any]) -> None:
        """Append one finished game to the stream, never raising: while Redis fails, episodes
        wait in a backlog (at most ``max_backlog``; older ones beyond are counted in
        ``backlog_dropped``) and are sent, in order, at the first retry that works."""
        self._backlog.append(row)
        if len(self._backlog) > self.max_backlog:
            del self._backlog[0]
            self.backlog_dropped += 1
        if self._outage and time.monotonic() < self._retry_at:
            return
        self._send_backlog()

    def _send_backlog(self) -> None:
        try:
            self.add_episodes(self._backlog)
        except Exception as exc:
            self._failed(exc)
            return
        sent, self._backlog = len(self._backlog), []
        self._recovered(sent)

    def _failed(self, exc: BaseException) -> None:
        """Count a failed write; warn at the first of an outage; retry after 1 s, 2 s, ... 30 s."""
        self.errors += 1
        if self.on_error is not None:
            self.on_error()
        if not self._outage:
            self._outage = True
            why = self.redact(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
            print(
                f"apex-pong: warning: Redis at {self.shown_url} failed ({why}); the run goes on, keeps "
                "its episodes for Redis and retries (failures: apex_store_errors_total)",
                file=sys.stderr,
                flush=True,
            )
        self._outage_failures += 1
        self._retry_at = time.monotonic() + self._backoff.compute(self._outage_failures)

    def _recovered(self, sent: int = 0) -> None:
        if self._outage:
            self._outage = False
            self._outage_failures = 0
            print(
                f"apex-pong: Redis at {self.shown_url} answers again ({sent} waiting episode(s) sent)",
                file=sys.stderr,
                flush=True,
            )

    def finish(self, summary: Mapping[str, Any]) -> None:
        """The run's final state from its ``summary``, then the connection closed."""
        if self._backlog:
            self._send_backlog()
        try:
            self.write_run(
                status="interrupted" if summary.get("interrupted") else "finished",
                env_steps=int(summary["env_steps"]),
                learner_updates=int(summary["learner_updates"]),
                eval_mean_reward=(summary.get("eval") or {}).get("mean_reward"),
            )
        except Exception as exc:
            print(
                f"apex-pong: warning: run state not written to Redis at {self.shown_url} "
                f"({self.redact(str(exc))})",
                file=sys.stderr,
            )
        self.close()

    # ------------------------------------------------------------------ shared medium
    def set_medium(self, step: int, speed: float) -> None:
        """The shared medium's clock now: its ``step`` and ``speed``."""
        self.client.hset(
            self.key("medium"),
            mapping={
                "step": msgpack.packb(int(step), use_bin_type=True),
                "speed": msgpack.packb(float(speed), use_bin_type=True),
            },
        )

    def medium(self) -> dict[str, Any] | None:
        """``{"step": int, "speed": float}`` of the shared medium, or None (no shared medium)."""
        raw = self.client.hgetall(self.key("medium"))
        if not raw:
            return None
        return {k.decode(): msgpack.unpackb(v, raw=False) for k, v in raw.items()}

    # ------------------------------------------------------------------ episodes
    def add_episodes(self, rows: Iterable[Mapping[str, Any]]) -> int:
        """Append finished games (the fields of ``episodes.csv``) to the stream; returns how many."""
        pipe = self.client.pipeline(transaction=False)
        count = 0
        for row in rows:
            fields = {name: msgpack.packb(_plain(row[name]), use_bin_type=True) for name in EPISODE_FIELDS}
            pipe.xadd(self.key("episodes"), fields, maxlen=self.max_episodes, approximate=True)
            count += 1
        if count:
            pipe.execute()
        return count

    def episodes(self, after: str = "-", count: int | None = None) -> list[tuple[str, dict[str, Any]]]:
        """``(entry id, row)`` of the stream from ``after`` on ("-": the start), oldest first."""
        start = after if after == "-" else f"({after}"
        entries = self.client.xrange(self.key("episodes"), min=start, max="+", count=count)
        return [
            (_decode_key(eid), {_decode_key(k): decode_value(v) for k, v in fields.items()})
            for eid, fields in entries
        ]

    def close(self) -> None:
        self.client.close()


def open_store(cfg: Any, run_name: str, on_error: Callable[[], None] | None = None) -> RedisStore | None:
    """The run's store when ``cfg.redis_url`` is set (its settings written), else None.
    ``on_error`` is called at every failed write (the trainers count them in their metrics)."""
    if not getattr(cfg, "redis_url", None):
        return None
    store = RedisStore(cfg.redis_url, run_name)
    store.on_error = on_error
    store.write_run(cfg.to_saved_dict(), status="running")
    return store


MAX_VALUE_BYTES = 1 << 20  # a run's settings or one episode field: a few hundred bytes


def decode_value(raw: Any) -> Any:
    """One msgpack value read from Redis (a setting, a state field, an episode field).

    Plain data only (msgpack has no code objects); garbage, a truncated or an oversized value is
    a ValueError.
    """
    if not isinstance(raw, (bytes, bytearray, memoryview)):
        raise ValueError(f"a stored value is {type(raw).__name__}; allowed: msgpack bytes")
    if len(raw) > MAX_VALUE_BYTES:
        raise ValueError(f"a stored value of {len(raw)} bytes is too large; allowed: <= {MAX_VALUE_BYTES}")
    try:
        return msgpack.unpackb(raw, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several types for garbage
        raise ValueError(f"a stored value is not msgpack ({type(exc).__name__})") from None


def decode_weights(version: Any, data: Any) -> tuple[int, dict[str, np.ndarray]]:
    """``(version, weights)`` from the ``weights`` hash's two fields; ValueError for anything else."""
    try:
        text = version.decode("ascii") if isinstance(version, (bytes, bytearray)) else str(version)
        number = int(text)
    except (UnicodeDecodeError, ValueError):
        shown = str(version)[:40]
        raise ValueError(f"stored weights version {shown!r} is invalid; allowed: an integer") from None
    if number < 0:
        raise ValueError(f"stored weights version {number} is invalid; allowed: an integer >= 0")
    return number, unpack_batch(data)


def _decode_key(raw: Any) -> str:
    try:
        return raw.decode() if isinstance(raw, (bytes, bytearray)) else str(raw)
    except UnicodeDecodeError:
        raise ValueError("a stored field name is not UTF-8") from None


def _plain(value: Any) -> Any:
    """numpy scalars as Python numbers (msgpack knows only the latter)."""
    return value.item() if isinstance(value, np.generic) else value
