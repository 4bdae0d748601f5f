"""The suite's tiers (docs/testing.md): a test that starts a real router or real processes is marked `integration`,
one that takes more than SLOW_S is marked `slow`, and `./dev test -m "not slow"` is the edit loop's tier.

After every run the summary names each test that took more than SLOW_S (setup, call and teardown together) without
the `slow` mark; `--check-slow` makes that fail the run. Time on a shared machine says as much about the machine as
about the test, so only a run that asks for it (an idle machine's) fails on it.

Under pytest-xdist (`-n 2`) each worker, and every process it starts, draws router ports from a share of the
port range of its own (BJOT_PORT_SHARE, common.ports), so workers never draw the same port.
"""

from __future__ import annotations

import os
from collections import defaultdict
from collections.abc import Iterator

import pytest

from common.ports import SHARE_ENV, free_port
from common.zenoh_cli import ZenohOptions, open_session

#: A test above this many seconds belongs in the slow tier (the ini option `slow_seconds` overrides it).
SLOW_S = 20.0

_limit = SLOW_S
_seconds: defaultdict[str, float] = defaultdict(float)
_slow: set[str] = set()


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--check-slow", action="store_true",
                     help=f"fail the run when a test not marked slow took more than {SLOW_S:.0f} s (idle machine)")
    parser.addini("slow_seconds", f"seconds above which a test must be marked slow (default {SLOW_S:.0f})",
                  default=str(SLOW_S))


def pytest_configure(config: pytest.Config) -> None:
    global _limit
    _limit = float(config.getini("slow_seconds"))
    # Under pytest-xdist each worker (and every process it starts) draws router ports from a share of its own.
    worker, workers = os.environ.get("PYTEST_XDIST_WORKER"), os.environ.get("PYTEST_XDIST_WORKER_COUNT")
    if worker and workers and worker.removeprefix("gw").isdigit():
        # modulo: a worker xdist starts in place of a crashed one is numbered past the count (gw2 of 2)
        os.environ[SHARE_ENV] = f"{int(worker.removeprefix('gw')) % int(workers)}/{int(workers)}"


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    # Called in the controller for every phase, also under pytest-xdist: the phases of one test add up.
    _seconds[report.nodeid] += report.duration
    if "slow" in report.keywords:
        _slow.add(report.nodeid)


def unmarked_slow_tests() -> list[tuple[float, str]]:
    """(seconds, node id) of every test that ran over the limit without the slow mark, slowest first."""
    return sorted(((s, n) for n, s in _seconds.items() if s > _limit and n not in _slow), reverse=True)


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    over = unmarked_slow_tests()
    if over:
        terminalreporter.write_sep("=", f"{len(over)} test(s) over {_limit:g} s without @pytest.mark.slow")
        for seconds, nodeid in over:
            terminalreporter.write_line(f"{seconds:7.1f} s  {nodeid}")


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if session.config.getoption("--check-slow") and unmarked_slow_tests() and exitstatus == 0:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


@pytest.fixture(scope="module")
def endpoint() -> Iterator[str]:
    """A Zenoh router in the test process on 127.0.0.1 (scouting off), one per test module: its endpoint."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(ZenohOptions(mode="router", connect=[], listen=[ep]))
    try:
        yield ep
    finally:
        router.close()
