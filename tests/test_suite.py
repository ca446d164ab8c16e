"""The test session itself: its summary says why tests skipped."""

from __future__ import annotations

from pathlib import Path

CONFTEST = Path(__file__).with_name("conftest.py")


def test_the_summary_names_each_skip_reason_once_with_its_count(pytester):
    pytester.makeconftest(CONFTEST.read_text())
    pytester.makepyfile(test_some="""
        import pytest

        @pytest.mark.parametrize("k", range(3))
        def test_without_data(k):
            pytest.skip("RUM validation files not found at /nowhere")

        def test_without_ray():
            pytest.importorskip("no_such_module_here", reason="Ray is not installed")

        def test_runs():
            pass
    """)
    result = pytester.runpytest("-q")
    result.assert_outcomes(passed=1, skipped=4)
    out = result.stdout.str()
    assert "4 skipped, 2 reasons" in out
    lines = [line.split(None, 1) for line in out.splitlines() if "not found at" in line or "not installed" in line]
    assert sorted(lines) == [["1", "Ray is not installed"], ["3", "RUM validation files not found at /nowhere"]]
    # -rs lists every skip already: no second list
    verbose = pytester.runpytest("-q", "-rs").stdout.str()
    assert "2 reasons" not in verbose and verbose.count("not found at /nowhere") == 1
