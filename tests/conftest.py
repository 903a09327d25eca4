"""Shared fixtures: the real FRED sample in ../shared/fred-sample, laid out as FRED roots (shared
functions are in helpers.py). Tests whose data or optional packages are missing skip with the reason;
with ``DRONECAST_NO_SKIPS=1`` (``.ci/run`` sets it) any skip fails the run instead, so CI cannot pass
without them."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

pytest.register_assert_rewrite("helpers")  # its asserts report like the tests' own

REPO = Path(__file__).resolve().parents[1]
SAMPLE = Path(os.environ.get("DRONECAST_FRED_SAMPLE", REPO.parent / "shared" / "fred-sample"))
NO_SKIPS = "DRONECAST_NO_SKIPS"  # =1: a skip fails the run (NoSkips below)


@pytest.fixture(scope="session")
def sample() -> Path:
    """The real FRED sample; its absence skips (and so fails a DRONECAST_NO_SKIPS=1 run)."""
    if not (SAMPLE / "recordings" / "0" / "coordinates.txt").is_file():
        pytest.skip(f"FRED sample not found at {SAMPLE} (set DRONECAST_FRED_SAMPLE)")
    return SAMPLE


@pytest.fixture()
def real_root(tmp_path: Path, sample: Path) -> Path:
    """Flat FRED root: recording 0 in the train list, 132 in the test list."""
    from helpers import make_root

    return make_root(tmp_path / "fred", sample, train=[0], test=[132])


class NoSkips:
    """DRONECAST_NO_SKIPS=1: every skip (a test's, a fixture's, a module's importorskip; not an xfail)
    fails the run. The run still goes to its end, and the summary names each skip and its reason."""

    def __init__(self) -> None:
        self.skips: list[tuple[str, str]] = []

    def _note(self, report) -> None:
        if report.skipped and not hasattr(report, "wasxfail"):
            reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
            self.skips.append((report.nodeid, reason))

    def pytest_runtest_logreport(self, report) -> None:
        self._note(report)

    def pytest_collectreport(self, report) -> None:
        self._note(report)

    @pytest.hookimpl(trylast=True)
    def pytest_sessionfinish(self, session) -> None:
        if self.skips and session.exitstatus in (pytest.ExitCode.OK, pytest.ExitCode.NO_TESTS_COLLECTED):
            session.exitstatus = pytest.ExitCode.TESTS_FAILED

    def pytest_terminal_summary(self, terminalreporter) -> None:
        if self.skips:
            terminalreporter.section(f"{NO_SKIPS}=1: {len(self.skips)} skip(s), which fail this run", red=True)
            for nodeid, reason in self.skips:
                terminalreporter.line(f"SKIPPED {nodeid or '(collection)'}: {reason}")


def pytest_configure(config) -> None:
    if os.environ.get(NO_SKIPS) == "1":
        config.pluginmanager.register(NoSkips(), "dronecast-no-skips")
