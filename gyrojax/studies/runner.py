r"""Running a study: static groups, blocks over devices, chunks in time, resume.

`run_study(study, out_dir)` groups the grid by static configuration (`static_groups`),
builds each group's trajectories (`group_trajectories`), cuts them into blocks of
`Study.device_batch` and runs one block per device of every process per compiled call
(`gyrojax.studies.sharding`; the last call padded with copies of a real trajectory). Each
call's scan runs in chunks of `Study.chunk_s` carrying the loop state (`scan_rows`, the
numbers of one `run_closed_loop`), reduced to statistics on the device
(`chunk_statistics`); each process saves its own blocks' chunks under `out_dir/chunks`
(`ChunkStore`) and a rerun, on any number of processes or devices, resumes from them.
At the end each process turns its trajectories into metrics, they are gathered once
(`gyrojax.distributed.allgather_bytes`) and the dataset is built (`build_dataset`).
`max_chunks` stops after that many new chunks (one per block and span of time; the
last call may finish a few more): the study then resumes on the next call.
"""

from __future__ import annotations

import functools
import json
import math
import time
from dataclasses import dataclass

import jax
import numpy as np

from ..distributed import agree, allgather_bytes, barrier, broadcast
from ..errors import ConfigError
from ..loop import initial_state
from ..loop.run import scan_rows
from .batch import Trajectories, group_trajectories
from .metrics import (
    WindowSpec,
    chunk_statistics,
    merge_statistics,
    point_metrics,
    trajectory_metrics,
)
from .sharding import (
    batch_mesh,
    batch_sharding,
    from_local,
    is_writer,
    local_rows,
    local_slots,
    maybe_initialize_distributed,
    replicated,
)
from .store import ChunkStore
from .study import Study, static_groups


@dataclass
class StudyRun:
    """What `run_study` did: the dataset when complete, and how it ran."""

    study: Study
    dataset: object  # xarray.Dataset, or None while incomplete
    complete: bool
    chunks_computed: int
    chunks_total: int
    wall_s: float
    devices: int
    processes: int
    trajectories: int


def window_spec(study: Study, config) -> tuple[WindowSpec, int]:
    """The metrics layout of a group and the plant groups per chunk."""
    trace_rows = int(round(study.output_rate_hz / study.trace_rate_hz))
    unit = math.lcm(trace_rows, config.rows_per_group)
    rows = max(unit, int(math.ceil(study.chunk_s * study.output_rate_hz / unit)) * unit)
    rows = min(rows, int(math.ceil(config.n_rows / unit)) * unit)
    n_rows = config.n_rows
    window0 = n_rows - int(round(study.window_s * study.output_rate_hz))
    spec = WindowSpec(n_rows, window0, rows, trace_rows, 1.0 / study.output_rate_hz)
    return spec, rows // config.rows_per_group


@functools.lru_cache(maxsize=16)
def compiled_chunk(config, spec: WindowSpec, groups_per_chunk: int, treedef, flags: tuple):
    """The jitted chunk of a batch: `(leaves, keys, state, group0) -> (state, stats)`."""
    axes = jax.tree.unflatten(treedef, [0 if f else None for f in flags])
    row_groups = config.rows_per_group

    def one(params, key, state, group0):
        state, tel = scan_rows(params, config, key, state, group0, groups_per_chunk, batched=True)
        return state, chunk_statistics(tel, params, group0 * row_groups, spec)

    def call(leaves, keys, state, group0):
        params = jax.tree.unflatten(treedef, leaves)
        return jax.vmap(one, in_axes=(axes, 0, 0, None))(params, keys, state, group0)

    def start(leaves):
        params = jax.tree.unflatten(treedef, leaves)
        return jax.vmap(lambda p: initial_state(p, config), in_axes=(axes,))(params)

    return jax.jit(call), jax.jit(start)


def _trajectory_info(tr: Trajectories) -> list[dict]:
    """Per trajectory: the controller and device numbers `trajectory_metrics` needs."""
    p = tr.params
    n = tr.n

    def col(x):
        a = np.asarray(x, float)
        return np.broadcast_to(a, (n,)) if a.ndim == 0 else a

    c, r, el = p.controller, p.resonator, p.electronics
    cols = {
        "offset_hz": col(c.reference_offset_hz),
        "f_center_hz": col(c.f_center_hz),
        "pll_range_hz": col(c.pll_range_hz),
        "fx_hz": col(r.fx_hz),
        "Qx": col(r.Qx),
        "trim_deg": col(el.carrier_phase_deg),
        "on_s": col(c.compensation_on_s),
    }
    return [{k: float(v[i]) for k, v in cols.items()} for i in range(n)]


def _open_store(study: Study, out_dir, fresh: bool) -> ChunkStore:
    """The resume files: process 0 opens them first (it may remove them, it writes the
    manifest), then the others; every process raises if any could not."""
    folder = f"{out_dir}/chunks"
    store, error = None, None
    for owner in (True, False):
        if owner == is_writer():
            try:
                store = ChunkStore(
                    folder, study.digest(), study.device_batch, fresh=fresh, owner=owner
                )
            except ConfigError as e:
                error = e
        if owner:
            barrier("gyrojax-design-store")
    if not agree(error is None):
        raise error or ConfigError(
            f"{folder}: another process of this run could not open the resume files (its "
            f"message says why)"
        )
    return store


def run_study(
    study: Study,
    out_dir=None,
    *,
    progress: bool = False,
    max_chunks: int | None = None,
    fresh: bool = False,
) -> StudyRun:
    """Run `study` (see the module docstring); resumable when `out_dir` is given.

    **Arguments:**

    - `study`: the `Study`.
    - `out_dir`: folder for the resume files (`out_dir/chunks`); None keeps nothing.
    - `progress`: a tqdm bar over chunks on stderr (process 0's).
    - `max_chunks`: stop once this many new chunks are done (None: run to the end).
    - `fresh`: discard the resume files of a previous run first.

    **Returns:** a `StudyRun`; `dataset` is the `xarray.Dataset` once complete (on
    every process of a multi-process run).
    """
    from tqdm import tqdm

    from .results import build_dataset

    t0 = time.perf_counter()
    maybe_initialize_distributed()
    mesh = batch_mesh()
    n_dev = jax.device_count()
    slots = local_slots(mesh)
    bs, rep = batch_sharding(mesh), replicated(mesh)
    store = _open_store(study, out_dir, fresh) if out_dir is not None else None
    groups = static_groups(study)
    plans = []
    for static, settings in groups:
        tr = group_trajectories(study, static, settings)
        spec, gpc = window_spec(study, tr.config)
        n_chunks = -(-spec.n_rows // spec.rows_per_chunk)
        n_blocks = -(-tr.n // study.device_batch)
        plans.append((tr, spec, gpc, n_chunks, n_blocks))
    total = sum(p[3] * p[4] for p in plans)
    # Finished chunks per block, as process 0 reads them: every process follows one plan.
    done_all = np.zeros((len(plans), max(p[4] for p in plans)), np.int64)
    if store is not None and is_writer():
        for g, (_, _, _, n_chunks, n_blocks) in enumerate(plans):
            for b in range(n_blocks):
                done_all[g, b] = min(store.done(g, b), n_chunks)
    done_all = broadcast(done_all)
    done_before = int(done_all.sum())
    computed = 0
    complete = True
    db = study.device_batch
    rows = n_dev * db  # trajectories per compiled call
    mine = slice(slots.start * db, slots.stop * db)  # this process's rows of a call
    stats_of: dict = {}  # (group, block) -> [chunk stats of the block], own blocks only
    bar = tqdm(
        total=total,
        initial=done_before,
        unit="chunk",
        desc="design study",
        disable=not (progress and is_writer()),
    )
    with bar:
        for g, (tr, spec, gpc, n_chunks, n_blocks) in enumerate(plans):
            leaves = jax.tree.leaves(tr.params)
            treedef = jax.tree.structure(tr.params)
            call, start = compiled_chunk(tr.config, spec, gpc, treedef, tr.batched)
            for w0 in range(0, n_blocks, n_dev):
                blocks = list(range(w0, min(w0 + n_dev, n_blocks)))
                own = [(i, w0 + i) for i in slots if w0 + i < n_blocks]  # (slot, block)
                done = [int(done_all[g, b]) for b in blocks]
                first = done[0] if len(set(done)) == 1 else 0
                for _, b in own:
                    stats_of[(g, b)] = [store.load_stats(g, b, c) for c in range(first)]
                if first >= n_chunks:
                    continue
                if max_chunks is not None and computed >= max_chunks:
                    complete = False
                    break
                # The call's trajectories: every block of db, padded with real copies.
                idx = np.concatenate([np.arange(b * db, (b + 1) * db) for b in blocks])
                idx = np.concatenate([idx, np.full(rows - len(idx), idx[-1])])
                idx = np.minimum(idx, tr.n - 1)[mine]
                glv = [
                    from_local(leaf[idx], bs, rows) if f else from_local(leaf, rep)
                    for leaf, f in zip(leaves, tr.batched, strict=True)
                ]
                keys = from_local(tr.keys[idx], bs, rows)
                if first == 0:
                    state = start(glv)
                else:
                    per_slot = []
                    for i in slots:  # a slot past the last block runs its last trajectory
                        saved = store.load_state(g, min(w0 + i, n_blocks - 1))
                        if w0 + i >= n_blocks:
                            saved = [np.repeat(a[-1:], db, axis=0) for a in saved]
                        per_slot.append(saved)
                    state_def = jax.tree.structure(jax.eval_shape(start, glv))
                    host = [np.concatenate(ls, axis=0) for ls in zip(*per_slot, strict=True)]
                    state = jax.tree.unflatten(state_def, [from_local(h, bs, rows) for h in host])
                for c in range(first, n_chunks):
                    if max_chunks is not None and computed >= max_chunks:
                        complete = False
                        break
                    g0 = from_local(np.asarray(c * gpc, dtype=np.int64), rep)
                    state, stats = call(glv, keys, state, g0)
                    host_stats = {k: local_rows(v) for k, v in stats.items()}
                    host_state = [local_rows(s) for s in jax.tree.leaves(state)] if store else None
                    for i, b in own:
                        sl = slice((i - slots.start) * db, (i - slots.start + 1) * db)
                        bstats = {k: v[sl] for k, v in host_stats.items()}
                        stats_of[(g, b)].append(bstats)
                        if store is not None:
                            store.save(g, b, c, bstats, [s[sl] for s in host_state])
                    computed += len(blocks)
                    bar.update(len(blocks))
                if not complete:
                    break
            if not complete:
                break
    wall = time.perf_counter() - t0
    n_traj = sum(p[0].n for p in plans)
    n_proc = jax.process_count()
    if not complete:
        return StudyRun(study, None, False, computed, total, wall, n_dev, n_proc, n_traj)
    # Each process's trajectories -> metrics; gathered once, to every process.
    local = []
    for g, (tr, spec, _, _, n_blocks) in enumerate(plans):
        info = _trajectory_info(tr)
        for w0 in range(0, n_blocks, n_dev):
            for b in (w0 + i for i in slots if w0 + i < n_blocks):
                chunks = stats_of[(g, b)]
                for j in range(min(db, tr.n - b * db)):
                    i = b * db + j
                    merged = merge_statistics(
                        [{k: v[j] for k, v in c.items()} for c in chunks], spec
                    )
                    m = trajectory_metrics(merged, study, spec, info[i])
                    local.append((int(tr.setting[i]), int(tr.device[i]), int(tr.kind[i]), m))
    points = {}
    for part in allgather_bytes(json.dumps(local, default=_json_scalar).encode()):
        for setting, device, kind, m in json.loads(part):
            points.setdefault((setting, device), {})[study.kinds[kind]] = m
    metrics = {k: point_metrics(v, study.applied_rate_dps) for k, v in points.items()}
    wall = time.perf_counter() - t0
    meta = {
        "wall_s": wall,
        "devices": n_dev,
        "processes": n_proc,
        "trajectories": n_traj,
        "chunks_total": total,
        "chunks_computed": computed,
        "static_groups": len(plans),
    }
    ds = build_dataset(study, metrics, plans[0][0].device_table, meta)
    return StudyRun(study, ds, True, computed, total, wall, n_dev, n_proc, n_traj)


def _json_scalar(value):
    """numpy scalars (bools, floats) as Python ones; floats round-trip exactly (repr)."""
    return value.item()
