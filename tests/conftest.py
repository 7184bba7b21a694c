"""Shared test settings.

With ``APEX_PONG_STRICT=1`` (set by ``.ci/run``) a skipped test is a failure: in CI every
service (Ray, redis-server, prometheus) is installed, so nothing may skip. That covers skips
inside a test or its fixtures and whole modules skipped while collected (``pytest.importorskip``
at import), and as a backstop the session fails if pytest still counted a skip.
"""

from __future__ import annotations

import os
import signal

import pytest

STRICT = os.environ.get("APEX_PONG_STRICT") == "1"


def pytest_configure(config) -> None:
    """A shell starts a background job (``cmd &`` in a script) with SIGINT ignored, and Python
    keeps an inherited "ignore": the tests that press Ctrl-C (SIGINT to their own process, or to
    a run they started) would then test nothing, and fail. They run as from a terminal."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if STRICT and report.skipped and not hasattr(report, "wasxfail"):
        report.outcome = "failed"
        report.longrepr = _strict_message(report)


def _strict_message(report) -> str:
    reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
    return f"skipped under APEX_PONG_STRICT=1 (CI): {reason}"


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    report = outcome.get_result()
    if STRICT and report.skipped:
        report.outcome = "failed"
        report.longrepr = _strict_message(report)


def pytest_sessionfinish(session, exitstatus):
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    if STRICT and reporter is not None and reporter.stats.get("skipped") and exitstatus == 0:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
