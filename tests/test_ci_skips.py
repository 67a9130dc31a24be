"""In CI a skip that hides a broken build fails; a platform fact (``platform:``) stays a skip."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest_plugins = ["pytester"]

SKIPS = """
import pytest

def test_missing_core():
    pytest.skip("C core not built")

def test_other_platform():
    pytest.skip("platform: Windows only")
"""


@pytest.mark.parametrize(("ci", "failed", "skipped"), [("true", 1, 1), ("", 0, 2)])
def test_ci_turns_build_skips_into_failures(
    pytester: pytest.Pytester, monkeypatch: pytest.MonkeyPatch, ci: str, failed: int, skipped: int
) -> None:
    monkeypatch.setenv("CI", ci)
    pytester.makeconftest(Path(__file__).with_name("conftest.py").read_text())
    pytester.makepyfile(test_skips=SKIPS)
    pytester.runpytest("-p", "no:cacheprovider").assert_outcomes(failed=failed, skipped=skipped)
