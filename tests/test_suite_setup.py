"""The suite's own setup (tests/conftest.py): the module order for the xdist workers and the
"figures" section, which a rename or a lost hook would break without failing a test."""

from pathlib import Path

from conftest import LONGEST_FIRST

pytest_plugins = ["pytester"]

TESTS = Path(__file__).parent


def test_every_longest_first_module_exists():
    assert [name for name in LONGEST_FIRST if not (TESTS / name).is_file()] == []


def test_figures_recorded_on_a_worker_are_printed_in_their_own_section(pytester):
    pytester.makeconftest((TESTS / "conftest.py").read_text())
    pytester.makepyfile(test_figure='def test_one(record_property):\n    record_property("figure", "L2 1.23 m")\n')
    result = pytester.runpytest_subprocess("-n", "2")
    result.assert_outcomes(passed=1)
    result.stdout.fnmatch_lines(["*= figures =*", "test_figure.py::test_one: L2 1.23 m"])
