"""Where the recordings shipped in the repository's `data/` folder are."""

from __future__ import annotations

from pathlib import Path

DATA_DIR = Path(__file__).resolve().parents[1] / "data"
DEFAULT_SWEEP = "chirp_20s.csv"
"""The bundled 20 s ±2 Hz chirp of the paper's resonator that `gyrojax fit` uses by default."""


def bundled_path(name: str) -> Path:
    """Path of a bundled recording; a clear error if the checkout has no `data/`."""
    p = DATA_DIR / name
    if not p.exists():
        raise FileNotFoundError(
            f"bundled recording {p} not found: gyrojax must be installed from a checkout "
            f"(pip install -e .) that has the data/ folder; regenerate it with "
            f"`python data/make_data.py`"
        )
    return p
