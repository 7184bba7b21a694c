"""The HTTP exporter of a run's metrics: ``/metrics`` on ``host:port``, and the final-scrape wait.

prometheus_client does the serving (``start_http_server`` on the run's own registry, never the
global one); this module adds what it has no notion of: where to bind by default, a log of the
scrapes it served, and, at the end of a run, a wait for the scraper's next visit
(:meth:`Exporter.await_final_scrape`), so that a short run's last figures still reach Prometheus.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import statistics
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from typing import Any

from prometheus_client import CollectorRegistry, start_http_server

from apex_pong.telemetry.metric_specs import check_finite_nonneg

__all__ = [
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "FINAL_SCRAPE_ENV_VAR",
    "FINAL_SCRAPE_MAX_S",
    "HOST_ENV_VAR",
    "Exporter",
    "ScrapeLog",
    "final_scrape_limit",
    "resolve_host",
    "stderr_line",
]

DEFAULT_PORT = 8000
# Loopback unless told otherwise; a container sets APEX_METRICS_HOST=0.0.0.0 so that Prometheus
# on the compose network can reach it (the port is then published on the host's 127.0.0.1 only).
DEFAULT_HOST = "127.0.0.1"
HOST_ENV_VAR = "APEX_METRICS_HOST"
# The longest a finished run waits for a scraper's next visit (see Exporter.await_final_scrape);
# 0 turns the wait off.
FINAL_SCRAPE_ENV_VAR = "APEX_FINAL_SCRAPE_S"
FINAL_SCRAPE_MAX_S = 30.0


def resolve_host(host: str | None) -> str:
    """``host``, or else ``$APEX_METRICS_HOST``, or else loopback."""
    return host if host is not None else os.environ.get(HOST_ENV_VAR, DEFAULT_HOST)


def final_scrape_limit() -> float:
    """``$APEX_FINAL_SCRAPE_S`` (default 30 s); ValueError for anything but seconds >= 0."""
    raw = os.environ.get(FINAL_SCRAPE_ENV_VAR, "").strip()
    if not raw:
        return FINAL_SCRAPE_MAX_S
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{FINAL_SCRAPE_ENV_VAR}={raw!r} is not allowed: seconds >= 0 (0: do not wait)")
    return value


class ScrapeLog:
    """The registry as the HTTP exporter sees it: every ``collect()`` is one scrape, and its start
    is noted (only the exporter reads through this; `Metrics.exposition` does not count)."""

    def __init__(self, registry: CollectorRegistry) -> None:
        self._registry = registry
        self._cond = threading.Condition()
        self.starts: deque[float] = deque(maxlen=16)  # time.monotonic() of the latest scrapes

    def _note(self) -> None:
        with self._cond:
            self.starts.append(time.monotonic())
            self._cond.notify_all()

    def collect(self) -> Iterable[Any]:
        self._note()
        return self._registry.collect()

    def restricted_registry(self, names: Iterable[str]) -> Any:  # ``/metrics?name[]=...``
        self._note()
        return self._registry.restricted_registry(names)

    def interval(self) -> float | None:
        """The median gap between the scrapes seen (None before the second one)."""
        with self._cond:
            starts = list(self.starts)
        gaps = [b - a for a, b in itertools.pairwise(starts) if b - a > 0.05]  # not one scrape's retry
        return statistics.median(gaps) if gaps else None

    def wait_after(self, since: float, timeout_s: float) -> bool:
        """Wait until a scrape starts after ``since`` (monotonic); False if none within the timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not (self.starts and self.starts[-1] > since):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True


def stderr_line(text: str) -> None:
    """``text`` as one line on stderr (what the final-scrape wait tells people by default)."""
    print(text, file=sys.stderr, flush=True)


class Exporter:
    """``/metrics`` of ``registry`` served on ``host:port`` (``port`` 0: no server, -1: an
    ephemeral port, see `port`), with the log of its scrapes.

    A bad ``$APEX_FINAL_SCRAPE_S`` fails here, at the start of a run, not when it is over.
    """

    def __init__(
        self, registry: CollectorRegistry, port: int = DEFAULT_PORT, host: str | None = None
    ) -> None:
        self.final_scrape_max_s = final_scrape_limit()
        self.host = resolve_host(host)
        self.port: int | None = None
        self.log = ScrapeLog(registry)
        self._server: Any = None
        self._thread: threading.Thread | None = None
        if port != 0:
            self._server, self._thread = start_http_server(
                0 if port == -1 else port, addr=self.host, registry=self.log
            )
            self.port = int(self._server.server_address[1])

    @property
    def url(self) -> str | None:
        """``http://host:port/metrics``, or None without a server."""
        if self.port is None:
            return None
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/metrics"

    def await_final_scrape(
        self, max_wait_s: float | None = None, say: Callable[[str], None] | None = stderr_line
    ) -> float | None:
        """At the end of a run: wait until a scraper that has visited fetches the final figures
        (see :meth:`apex_pong.telemetry.metrics.Metrics.await_final_scrape`)."""
        limit = self.final_scrape_max_s
        if max_wait_s is not None:
            limit = check_finite_nonneg("max_wait_s", max_wait_s)
        if self._server is None or not self.log.starts or limit == 0:
            return None
        interval = self.log.interval() or 10.0
        wait_s = min(limit, 1.5 * interval)
        if say is not None and wait_s > 2:
            say(f"apex-pong: waiting up to {wait_s:.0f} s for the last scrape of {self.url} "
                f"({FINAL_SCRAPE_ENV_VAR}=0: no wait)")  # fmt: skip
        t0 = time.monotonic()
        with contextlib.suppress(KeyboardInterrupt):
            self.log.wait_after(t0, wait_s)
        return time.monotonic() - t0

    def close(self) -> None:
        """Stop the server (if any). Safe to call twice."""
        server, self._server = self._server, None
        if server is not None:
            server.shutdown()
            server.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
