"""Module docstrings of `gyrojax` and `fitting` are at most 15 lines (docs/design.md §6).

What a module is, its public names and the design section that explains it; the
explanation itself lives in docs/design.md.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
MAX_LINES = 15

# Modules another engineer was editing in the session that shortened the others
# (closed-loop identification, the loop package, the sweep chain). Their docstrings are
# still longer than MAX_LINES; the next session shortens them and removes them here.
EXCLUDED = {
    "fitting/closed_loop_fit.py",
    "fitting/closed_loop_model.py",
    "fitting/closed_loop_start.py",
    "gyrojax/loop/__init__.py",
    "gyrojax/sweep.py",
}

MODULES = sorted(
    str(p.relative_to(ROOT))
    for package in ("gyrojax", "fitting")
    for p in (ROOT / package).rglob("*.py")
)


def docstring_lines(path: Path) -> int:
    doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8")), clean=False)
    return 0 if doc is None else len(doc.strip("\n").splitlines())


@pytest.mark.parametrize("module", [m for m in MODULES if m not in EXCLUDED])
def test_module_docstring_is_short(module):
    n = docstring_lines(ROOT / module)
    assert n <= MAX_LINES, f"{module}: module docstring has {n} lines, at most {MAX_LINES}"


def test_exclusions_are_current():
    """An excluded module that is short again, or gone, is taken off the list."""
    for module in sorted(EXCLUDED):
        path = ROOT / module
        assert path.exists(), f"{module} is excluded but does not exist"
        assert docstring_lines(path) > MAX_LINES, f"{module} is short now: remove it from EXCLUDED"


def test_counts_lines_as_the_issue_does(tmp_path):
    """The count is of the docstring's own lines, blank lines included."""
    f = tmp_path / "m.py"
    f.write_text('"""One.\n\nThree.\n"""\n', encoding="utf-8")
    assert docstring_lines(f) == 3
