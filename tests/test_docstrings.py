"""Module docstrings of `gyrojax` and `fitting` are at most 15 lines (docs/design.md §6).

What a module is, its public names and the design section that explains it; the
explanation itself lives in docs/design.md.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
MAX_LINES = 15

# Modules allowed a longer docstring (none now; a module added here must say why).
EXCLUDED: set[str] = set()

MODULES = sorted(
    str(p.relative_to(ROOT))
    for package in ("gyrojax", "fitting")
    for p in (ROOT / package).rglob("*.py")
)


def docstring_lines(path: Path) -> int:
    """Source lines of the module docstring, its quotes included."""
    body = ast.parse(path.read_text(encoding="utf-8")).body
    first = body[0] if body else None
    if not (isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant)):
        return 0
    if not isinstance(first.value.value, str):
        return 0
    return first.end_lineno - first.lineno + 1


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
    """The count is of the docstring's source lines: blank lines and the closing quotes'
    own line included, as a reader counts them."""
    f = tmp_path / "m.py"
    f.write_text('"""One.\n\nThree.\n"""\n', encoding="utf-8")
    assert docstring_lines(f) == 4
