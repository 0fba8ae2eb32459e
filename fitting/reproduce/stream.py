r"""Long closed-loop runs in chunks, reduced to binned means, resumable from saved chunks.

A run of the paper's durations is simulated `chunk_s` at a time with
`gyrojax.loop.run.scan_rows`, carrying the loop state; each chunk's telemetry is reduced
to means over bins of `bin_s`, so memory is O(chunk). Under `folder`: `manifest.json`
(format and the run's digest), `bins-NNNNN.npz` per chunk, `state.npz` (state after the
last finished chunk). Bins are written before the state that marks them finished, each
atomically, so a killed run resumes with the numbers of an uninterrupted one (noise keys
depend on the global row index only); a folder of another digest is started over.

Public names: `streamed_run`, `StreamedRun`, `ChunkFolder`, `run_digest`. The layout
follows `gyrojax.studies.store` (docs/design.md §14); `gyrojax reproduce` is §9.
"""

from __future__ import annotations

import hashlib
import io
import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import jax
import numpy as np

from gyrojax.io import atomic_write_bytes, atomic_write_text
from gyrojax.loop import LoopConfig, LoopParams, initial_state
from gyrojax.loop.run import scan_rows

FORMAT = "gyrojax-reproduce-chunks/1"

_scan = jax.jit(scan_rows, static_argnums=(1, 5))


def _npz_bytes(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def run_digest(params: LoopParams, config: LoopConfig, seed: int, extra: dict) -> str:
    """SHA-256 of everything that decides a run's numbers: config, parameter leaves, seed."""
    h = hashlib.sha256()
    h.update(json.dumps(config.to_json(), sort_keys=True, default=str).encode())
    h.update(json.dumps({"seed": int(seed), **extra}, sort_keys=True).encode())
    for leaf in jax.tree.leaves(params):
        a = np.ascontiguousarray(np.asarray(leaf, dtype=np.float64))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


class ChunkFolder:
    """The resume files of one streamed run under `folder` (see the module docstring)."""

    def __init__(self, folder, digest: str):
        self.folder = Path(folder)
        manifest = {"format": FORMAT, "digest": digest}
        path = self.folder / "manifest.json"
        old = None
        if path.exists():
            try:
                old = json.loads(path.read_text())
            except (OSError, ValueError):
                old = None
        if old != manifest:
            if self.folder.exists():
                shutil.rmtree(self.folder)
            self.folder.mkdir(parents=True)
            atomic_write_text(path, json.dumps(manifest, indent=2) + "\n")

    def done(self) -> int:
        """Finished chunks (0 when none)."""
        path = self.folder / "state.npz"
        if not path.exists():
            return 0
        with np.load(path) as z:
            return int(z["chunk"]) + 1

    def load_state(self) -> list[np.ndarray]:
        with np.load(self.folder / "state.npz") as z:
            return [z[f"leaf{i}"] for i in range(int(z["n_leaves"]))]

    def load_bins(self, chunk: int) -> dict:
        with np.load(self.folder / f"bins-{chunk:05d}.npz") as z:
            return {k: z[k] for k in z.files}

    def save(self, chunk: int, bins: dict, state: list) -> None:
        """Write a finished chunk: its bins, then the state that marks it done."""
        atomic_write_bytes(self.folder / f"bins-{chunk:05d}.npz", _npz_bytes(bins))
        leaves = {f"leaf{i}": np.asarray(a) for i, a in enumerate(state)}
        atomic_write_bytes(
            self.folder / "state.npz",
            _npz_bytes({"chunk": np.asarray(chunk), "n_leaves": np.asarray(len(state)), **leaves}),
        )


@dataclass(frozen=True)
class StreamedRun:
    """Binned channels of a run (`bins[name]`, one value per bin; `time_s` the bin
    centres), how many chunks this call computed and how many it loaded."""

    bins: dict
    bin_s: float
    chunks_computed: int
    chunks_loaded: int


CHUNK_COUNTER = {"computed": 0, "loaded": 0}
"""Chunks computed and resumed by this process (all runs): tests check that a resume
recomputes none; the runner says how many an experiment resumed."""


def streamed_run(
    params: LoopParams,
    config: LoopConfig,
    seed: int,
    folder,
    *,
    channels: tuple[str, ...],
    bin_s: float = 0.1,
    chunk_s: float = 10.0,
    progress: bool = False,
    desc: str = "closed loop",
    on_chunk: Callable[[int], None] | None = None,
) -> StreamedRun:
    """Simulate `config.duration_s` in chunks of `chunk_s`, keeping bin means of `channels`.

    **Arguments:**

    - `params`, `config`: the run (`config.duration_s` a whole number of bins).
    - `seed`: PRNG seed of the noise (`jax.random.PRNGKey(seed)`).
    - `folder`: where the chunks and the state are saved; a rerun resumes from them.
    - `channels`: `Telemetry` fields to keep.
    - `bin_s`: bin length (a whole number of telemetry rows, dividing the chunk).
    - `chunk_s`: simulated seconds per jitted call (rounded to whole bins and plant groups).
    - `progress`: a tqdm bar in simulated seconds.
    - `on_chunk`: called with the index of every chunk finished and saved (tests use it
      to interrupt a run).
    """
    from tqdm import tqdm

    row_s = config.decimation * config.sample_period_s
    bin_rows = int(round(bin_s / row_s))
    unit = int(np.lcm(bin_rows, config.rows_per_group))
    if config.n_rows % bin_rows:
        raise ValueError(f"duration {config.duration_s} s is not a whole number of {bin_s} s bins")
    rows_per_chunk = max(unit, int(round(chunk_s / row_s / unit)) * unit)
    groups_per_chunk = rows_per_chunk // config.rows_per_group
    n_chunks = -(-config.n_rows // rows_per_chunk)
    digest = run_digest(params, config, seed, {"bin_rows": bin_rows, "rows": rows_per_chunk})
    store = ChunkFolder(folder, digest)
    key = jax.random.PRNGKey(seed)
    state = initial_state(params, config)
    treedef = jax.tree.structure(state)
    done = min(store.done(), n_chunks)
    if done:
        state = jax.tree.unflatten(treedef, [jax.numpy.asarray(a) for a in store.load_state()])
    total = round(config.n_rows * row_s, 6)
    CHUNK_COUNTER["loaded"] += done
    with tqdm(total=total, unit="s", disable=not progress, desc=desc) as bar:
        bar.update(round(min(total, done * rows_per_chunk * row_s), 6))
        for c in range(done, n_chunks):
            state, tel = _scan(params, config, key, state, c * groups_per_chunk, groups_per_chunk)
            keep = min(rows_per_chunk, config.n_rows - c * rows_per_chunk)
            bins = {
                name: np.asarray(getattr(tel, name))[:keep].reshape(-1, bin_rows).mean(axis=1)
                for name in channels
            }
            store.save(c, bins, [np.asarray(a) for a in jax.tree.leaves(state)])
            CHUNK_COUNTER["computed"] += 1
            bar.update(round(keep * row_s, 6))
            if on_chunk is not None:
                on_chunk(c)
    parts = [store.load_bins(c) for c in range(n_chunks)]
    out = {name: np.concatenate([p[name] for p in parts]) for name in channels}
    out["time_s"] = (np.arange(config.n_rows // bin_rows) + 0.5) * bin_rows * row_s
    return StreamedRun(out, bin_rows * row_s, n_chunks - done, done)
