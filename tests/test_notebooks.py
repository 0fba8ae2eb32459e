"""Every notebook in `notebooks/` runs top to bottom (nbclient, a fresh kernel each).

A broken example fails the suite. Each notebook is its own test; the kernel imports the
checkout's packages (the repository root is put first on its `PYTHONPATH`) and runs in
an unrelated empty folder, so a notebook that depends on the working directory fails.
A warning printed to the notebook's stderr (e.g. tqdm's "IProgress not found") fails too.
Notebooks whose work has a size read `GYROJAX_NOTEBOOK_SIZE` (set to `ci` here: the small
size that keeps each under a minute on 2 cores; unset, a reader gets the full size).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
TIMEOUT_S = 600


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path, monkeypatch, tmp_path):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pythonpath = os.environ.get("PYTHONPATH")
    monkeypatch.setenv("PYTHONPATH", str(ROOT) + (os.pathsep + pythonpath if pythonpath else ""))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("GYROJAX_NOTEBOOK_SIZE", "ci")
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb,
        timeout=TIMEOUT_S,
        kernel_name="python3",
        resources={"metadata": {"path": str(tmp_path)}},
    )
    client.execute()
    errors = [
        out
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.get("outputs", [])
        if out.get("output_type") == "error"
    ]
    assert not errors, errors
    warnings = [
        out.get("text", "")
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.get("outputs", [])
        if out.get("output_type") == "stream"
        and out.get("name") == "stderr"
        and "Warning" in out.get("text", "")
    ]
    assert not warnings, warnings


def test_there_are_notebooks():
    assert NOTEBOOKS, "notebooks/ holds no .ipynb files"
