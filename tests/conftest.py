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


# The compose test's image root (debootstrap, the wheelhouse, the venv in a chroot: about two
# minutes cold on 2 cores) is built in the background from the end of collection, while the other
# tests run; the test's own build then finds it in the cache and only imports it. Only when the
# compose test was collected and could run (root, the tools on PATH); its fixture waits for this.
# CI runs the fast tests first, two at a time (pytest-xdist), then the slow ones, this one among
# them, in a second pytest: only that second one selects it, so only it builds.
OFFLINE_ROOT_BUILD = pytest.StashKey["subprocess.Popen"]()
OFFLINE_CACHE_MADE = pytest.StashKey[str]()


def pytest_collection_modifyitems(config, items) -> None:
    """The compose test last (the others keep their order): its image root, built at the lowest
    priority from the end of collection, then has had every idle moment of the run to finish.

    A ``serial`` test must also be ``slow`` or ``integration``: CI's second selection, the slow
    ones two at a time, leaves out ``serial`` and its third runs only ``serial``; one marked
    ``serial`` alone would run twice (the fast selection takes it too)."""
    loose = [
        item.nodeid
        for item in items
        if item.get_closest_marker("serial")
        and not (item.get_closest_marker("slow") or item.get_closest_marker("integration"))
    ]
    if loose:
        raise pytest.UsageError(f"marked serial but neither slow nor integration: {', '.join(loose)}")
    items.sort(key=lambda item: item.get_closest_marker("compose") is not None)


def pytest_collection_finish(session) -> None:
    import shutil
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    if not any(item.get_closest_marker("compose") for item in session.items):
        return
    # Under pytest-xdist every worker collects the whole selection (the controller collects
    # nothing): one worker, gw0, builds, so the build runs once; a compose test that lands on
    # another worker finds no early build and its fixture builds everything itself.
    worker = getattr(session.config, "workerinput", {}).get("workerid")
    if worker not in (None, "gw0"):
        return
    tools = ("debootstrap", "chroot", "dockerd", "docker-compose")
    if os.geteuid() != 0 or any(shutil.which(t) is None for t in tools):
        return  # the test skips (or fails under STRICT) with its own reason
    script = Path(__file__).resolve().parents[1] / "deploy" / "offline" / "build-images.sh"
    cache = os.environ.get("APEX_PONG_OFFLINE_CACHE")
    if not cache:
        cache = tempfile.mkdtemp(prefix="apex-offline-")
        os.environ["APEX_PONG_OFFLINE_CACHE"] = cache
        session.config.stash[OFFLINE_CACHE_MADE] = cache
    log = open(Path(cache) / "root-build.log", "w")  # noqa: SIM115 (closed with the session)
    # At the lowest CPU priority (nice 19, inherited by debootstrap, pip and the chroot): it takes
    # the cores the tests leave idle (Ray starting, runs waiting) instead of slowing them. Beside
    # the experiments' e2e tests at nice 0 it made them 4.6x slower (fig4, fig6 and fig7: 230 s
    # instead of 50 alone); at nice 19 they took 116 s and the build 241 s instead of 213.
    session.config.stash[OFFLINE_ROOT_BUILD] = subprocess.Popen(
        ["nice", "-n", "19", str(script), "--cache", cache, "--root-only"],
        env={**os.environ, "PYTHON": sys.executable},
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


def pytest_unconfigure(config) -> None:
    build = config.stash.get(OFFLINE_ROOT_BUILD, None)
    if build is not None and build.poll() is None:  # the compose test did not run: stop it
        os.killpg(build.pid, signal.SIGTERM)
        build.wait(timeout=60)
    made = config.stash.get(OFFLINE_CACHE_MADE, None)
    if made:
        import shutil

        shutil.rmtree(made, ignore_errors=True)


@pytest.fixture(scope="session")
def offline_root_build(pytestconfig):
    """The background build of the compose test's image root (a Popen), or None if none started."""
    return pytestconfig.stash.get(OFFLINE_ROOT_BUILD, None)
