"""No test may skip silently: a skipped test prints its reason (``-rfEs`` in pyproject's addopts, which
lists failures and errors too), and the session fails when a test skipped that LANGFOLD_ALLOW_SKIPS does
not allow.

LANGFOLD_ALLOW_SKIPS is a comma-separated list of substrings of test ids (``test_ray``), or ``*`` for any
skip (a machine without the optional extras). CI (.ci/run, tox) installs every extra and sets none, so a
skip there means a test that did not run: a failure.
"""
from __future__ import annotations

import os

import pytest

_skipped: list[tuple[str, str]] = []


def _allowed(nodeid: str) -> bool:
    allowed = [part.strip() for part in os.environ.get("LANGFOLD_ALLOW_SKIPS", "").split(",") if part.strip()]
    return "*" in allowed or any(part in nodeid for part in allowed)


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    if report.skipped and not hasattr(report, "wasxfail") and not _allowed(report.nodeid):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        _skipped.append((report.nodeid, reason))


def pytest_terminal_summary(terminalreporter, exitstatus: int, config: pytest.Config) -> None:
    if _skipped:
        terminalreporter.section("unexpected skips (set LANGFOLD_ALLOW_SKIPS to allow them)", red=True)
        for nodeid, reason in _skipped:
            terminalreporter.line(f"{nodeid}: {reason}")


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if _skipped and exitstatus == pytest.ExitCode.OK:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
