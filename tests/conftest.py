"""Shared test settings.

With ``APEX_PONG_STRICT=1`` (set by ``.ci/run``) a skipped test is a failure: in CI every
service (Ray, redis-server, prometheus) is installed, so nothing may skip.
"""

from __future__ import annotations

import os

import pytest

STRICT = os.environ.get("APEX_PONG_STRICT") == "1"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if STRICT and report.skipped and not hasattr(report, "wasxfail"):
        report.outcome = "failed"
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.longrepr = f"skipped under APEX_PONG_STRICT=1 (CI): {reason}"
