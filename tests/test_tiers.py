"""tests/conftest.py's tier check: a test over the slow limit without the slow mark is named in the summary, and
fails the run under --check-slow; one marked slow is not named. The limit is lowered so that a short sleep (a lower
bound on a test's time, whatever the machine's load) crosses it."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest_plugins = ["pytester"]

CONFTEST = (Path(__file__).parent / "conftest.py").read_text()


def _suite(pytester: pytest.Pytester) -> None:
    pytester.makeconftest(CONFTEST)
    pytester.makeini("[pytest]\nslow_seconds = 0.2\nmarkers =\n    slow: slow\n")
    pytester.makepyfile(test_sleepers="""
import time
import pytest

def test_unmarked_sleeper():
    time.sleep(0.3)

@pytest.mark.slow
def test_marked_sleeper():
    time.sleep(0.3)
""")


def test_an_unmarked_slow_test_is_named(pytester: pytest.Pytester) -> None:
    _suite(pytester)
    result = pytester.runpytest("-p", "no:cacheprovider")
    result.assert_outcomes(passed=2)
    result.stdout.fnmatch_lines(["*1 test(s) over 0.2 s without @pytest.mark.slow*", "*test_unmarked_sleeper*"])
    assert "test_marked_sleeper" not in result.stdout.str().split("without @pytest.mark.slow")[1]


def test_check_slow_fails_the_run(pytester: pytest.Pytester) -> None:
    _suite(pytester)
    assert pytester.runpytest("-p", "no:cacheprovider", "--check-slow").ret == pytest.ExitCode.TESTS_FAILED
    assert pytester.runpytest("-p", "no:cacheprovider", "--check-slow", "-m", "slow").ret == pytest.ExitCode.OK
