r"""The resume files of a study: per-block chunk statistics and the latest loop state.

Layout under the study's output folder::

    chunks/manifest.json                 format, the study's digest, device_batch
    chunks/g00/b0000/stats-00000.npz     chunk 0's statistics of block 0 of group 0
    chunks/g00/b0000/state.npz           the loop state after the last finished chunk

A chunk's statistics are written before the state that says the chunk is finished
(`chunk` in `state.npz`), each atomically, so a study killed at any moment resumes from
its last finished chunk and never reads a half-written file. Blocks are
`Study.device_batch` trajectories whatever the number of devices, so a study may
resume on another device count or process count: in a multi-process run each process
writes the blocks it computed and process 0 the manifest (`owner`). A folder holding
another study's chunks (another digest) is refused."""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..io import atomic_write_bytes, atomic_write_text

FORMAT = "gyrojax-design-chunks/1"


def _process_index() -> int:
    import jax

    return jax.process_index()


def _npz_bytes(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


class ChunkStore:
    """Chunk files of one study under `folder` (see the module docstring).

    `fresh` removes what is there first; only the `owner` (process 0) removes the
    folder and writes the manifest; the other processes of a run open it afterwards and
    must find it (`--out` on a filesystem every process sees).
    """

    def __init__(self, folder, digest: str, device_batch: int, *, fresh=False, owner=True):
        self.folder = Path(folder)
        manifest = {"format": FORMAT, "digest": digest, "device_batch": device_batch}
        path = self.folder / "manifest.json"
        if fresh and owner and self.folder.exists():
            shutil.rmtree(self.folder)
        if path.exists():
            try:
                old = json.loads(path.read_text())
            except (OSError, ValueError):
                old = None
            if old != manifest:
                raise ConfigError(
                    f"{self.folder} holds the chunks of another study (or another "
                    f"device_batch); start over with --fresh, or choose another --out"
                )
        elif owner:
            self.folder.mkdir(parents=True, exist_ok=True)
            atomic_write_text(path, json.dumps(manifest, indent=2) + "\n")
        else:
            raise ConfigError(
                f"{path} is missing on process {_process_index()}: process 0 wrote it, so "
                f"--out must be a folder every process sees (a shared filesystem)"
            )

    def _block(self, group: int, block: int) -> Path:
        return self.folder / f"g{group:02d}" / f"b{block:04d}"

    def done(self, group: int, block: int) -> int:
        """Finished chunks of a block (0 when none)."""
        path = self._block(group, block) / "state.npz"
        if not path.exists():
            return 0
        with np.load(path) as z:
            return int(z["chunk"]) + 1

    def load_state(self, group: int, block: int) -> list[np.ndarray]:
        with np.load(self._block(group, block) / "state.npz") as z:
            n = int(z["n_leaves"])
            return [z[f"leaf{i}"] for i in range(n)]

    def load_stats(self, group: int, block: int, chunk: int) -> dict:
        with np.load(self._block(group, block) / f"stats-{chunk:05d}.npz") as z:
            return {k: z[k] for k in z.files}

    def save(self, group: int, block: int, chunk: int, stats: dict, state: list) -> None:
        """Write a finished chunk: its statistics, then the state that marks it done."""
        folder = self._block(group, block)
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(folder / f"stats-{chunk:05d}.npz", _npz_bytes(stats))
        leaves = {f"leaf{i}": np.asarray(a) for i, a in enumerate(state)}
        atomic_write_bytes(
            folder / "state.npz",
            _npz_bytes({"chunk": np.asarray(chunk), "n_leaves": np.asarray(len(state)), **leaves}),
        )
