"""Streamed telemetry: `iter_closed_loop_chunks` into `TelemetryWriter`, memory O(chunk)."""

import gc
import os
import tracemalloc
import weakref

import jax
import numpy as np
import pytest

from gyrojax.loop import TELEMETRY_CHANNELS, Telemetry
from gyrojax.loop.run import iter_closed_loop_chunks, run_closed_loop_jit, simulate_closed_loop
from gyrojax.scenario import build_scenario
from gyrojax.telemetry import TelemetryWriter, read_telemetry, write_telemetry

SEED = 11
# 2 s of the noisy paper run (the command's default scenario: 2000 rows, plant groups of
# 10 rows) in chunks of 300 rows: six full chunks and a last one of 200 rows, so the
# trimmed tail is exercised. Every test uses this chunk size (one compilation).
DURATION_S = 2.0
CHUNK_S = 0.3


@pytest.fixture(scope="module")
def run():
    sc = build_scenario("paper", duration_s=DURATION_S)
    key = jax.random.PRNGKey(SEED)
    chunks = list(iter_closed_loop_chunks(sc.params, sc.config, key, chunk_s=CHUNK_S))
    return sc, key, chunks


def _concat(chunks) -> Telemetry:
    return Telemetry(*(np.concatenate(col) for col in zip(*chunks, strict=True)))


def _stream(stem, sc, chunks):
    with TelemetryWriter(stem, sc.params, sc.config, seed=SEED, scenario="paper") as out:
        for chunk in chunks:
            out.write(chunk)
    return out.csv_file, out.json_file


@pytest.mark.slow
def test_chunks_are_the_run(run):
    """The iterator's chunks, concatenated, are `run_closed_loop`'s telemetry exactly
    (noise on: the keys depend on the global row index only). Measured bit-equal on
    this XLA; `test_loop.py::test_chunked_simulation_is_the_same_run` allows 1e-9 for
    two compilations that round differently."""
    sc, key, chunks = run
    assert [len(c.time_s) for c in chunks] == [300] * 6 + [200]
    whole = jax.tree.map(np.asarray, run_closed_loop_jit(sc.params, sc.config, key))
    parts = _concat(chunks)
    for name in TELEMETRY_CHANNELS:
        a, b = getattr(whole, name), getattr(parts, name)
        assert a.shape == b.shape == (sc.config.n_rows,)
        np.testing.assert_array_equal(b, a, err_msg=name)
    again = simulate_closed_loop(sc.params, sc.config, key, chunk_s=CHUNK_S)
    for name in TELEMETRY_CHANNELS:
        np.testing.assert_array_equal(getattr(again, name), getattr(parts, name))


@pytest.mark.slow
def test_streamed_file_is_the_one_shot_file(run, tmp_path):
    """Chunk by chunk, `TelemetryWriter` writes the bytes of `write_telemetry` on the
    whole run, CSV and sidecar, and the result reads back."""
    sc, _, chunks = run
    one = write_telemetry(tmp_path / "one", _concat(chunks), sc.params, sc.config, seed=SEED,
                          scenario="paper")  # fmt: skip
    streamed = _stream(tmp_path / "streamed", sc, chunks)
    for a, b in zip(one, streamed, strict=True):
        assert b.read_bytes() == a.read_bytes(), b
    assert os.stat(streamed[0]).st_mode == os.stat(one[0]).st_mode
    assert read_telemetry(streamed[0]).config == sc.config
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "one.csv", "one.json", "streamed.csv", "streamed.json"
    ]  # fmt: skip


class Boom(Exception):
    pass


@pytest.mark.slow
@pytest.mark.parametrize("error", [Boom, KeyboardInterrupt])
def test_an_interrupted_stream_leaves_nothing_behind(run, tmp_path, error):
    """An exception (or Ctrl-C) mid-stream removes the temporary files; an earlier
    recording at the same stem is left as it was."""
    sc, _, chunks = run
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    with pytest.raises(error):
        with TelemetryWriter(fresh / "run", sc.params, sc.config, seed=SEED) as out:
            out.write(chunks[0])
            out.write(chunks[1])
            assert len(list(fresh.iterdir())) == 1  # the temporary CSV, beside the target
            raise error
    assert list(fresh.iterdir()) == []
    old = tmp_path / "old"
    old.mkdir()
    (old / "run.csv").write_text("old csv\n")
    (old / "run.json").write_text("{}\n")
    with pytest.raises(error):
        with TelemetryWriter(old / "run", sc.params, sc.config, seed=SEED) as out:
            for i, chunk in enumerate(chunks):
                if i == 3:
                    raise error
                out.write(chunk)
    assert sorted(p.name for p in old.iterdir()) == ["run.csv", "run.json"]
    assert (old / "run.csv").read_text() == "old csv\n"
    assert (old / "run.json").read_text() == "{}\n"


@pytest.mark.slow
def test_a_short_or_long_stream_is_refused(run, tmp_path):
    """Too few rows at the end, or more than the run has, write nothing."""
    sc, _, chunks = run
    with pytest.raises(ValueError, match="1800 rows written, but the run has 2000"):
        _stream(tmp_path / "short", sc, chunks[:-1])
    with pytest.raises(ValueError, match="2300 rows, but the run has 2000"):
        _stream(tmp_path / "long", sc, [*chunks, chunks[0]])
    with pytest.raises(ValueError, match="column 'd_q' has shape"):
        _stream(tmp_path / "ragged", sc, [chunks[0]._replace(d_q=chunks[0].d_q[:-1])])
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_the_driver_keeps_no_chunk(run):
    """Once the consumer drops a chunk it is freed: the generator holds only the loop
    state between chunks."""
    sc, key, _ = run
    it = iter_closed_loop_chunks(sc.params, sc.config, key, chunk_s=CHUNK_S)
    refs = []
    for chunk in it:
        refs.append(weakref.ref(chunk.time_s))
        del chunk
        gc.collect()
        assert all(r() is None for r in refs[:-1])
    gc.collect()
    assert len(refs) == 7 and all(r() is None for r in refs)


def _peak(fn) -> int:
    """The Python-heap peak of `fn()` in bytes (tracemalloc: numpy buffers, strings)."""
    gc.collect()
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.mark.slow
def test_streaming_memory_does_not_grow_with_the_run(run, tmp_path):
    """The heap peak of streaming a run to disk is that of a chunk, not of the run.

    tracemalloc sees the numpy chunks and the CSV text (not XLA's own buffers, which
    are per chunk anyway). Streaming 2 s and 6 s in the same 300-row chunks, the peak
    may not grow by a tenth of the 4000 extra rows' columns (4000 x 15 x 8 B = 480 kB;
    their CSV text is twice that): a driver or writer that kept the chunks would grow
    by all of it. And at 2 s the streamed peak (one chunk: 36 kB of columns plus
    ~3 copies of its ~75 kB of text in `format_csv`, ~0.3 MB) is under a quarter of
    the one-shot path's (`simulate_closed_loop` + `write_telemetry`: all 2000 rows'
    columns, twice while concatenating, and ~3 copies of the 0.5 MB text).
    """
    sc, key, _ = run
    long = build_scenario("paper", duration_s=3 * DURATION_S)

    def streamed(s):
        def fn():
            chunks = iter_closed_loop_chunks(s.params, s.config, key, chunk_s=CHUNK_S)
            _stream(tmp_path / "streamed", s, chunks)

        return fn

    def one_shot():
        tel = simulate_closed_loop(sc.params, sc.config, key, chunk_s=CHUNK_S)
        write_telemetry(tmp_path / "one", tel, sc.params, sc.config, seed=SEED, scenario="paper")

    for s in (sc, long):
        streamed(s)()  # compile and warm the caches outside the measurement
    p_short, p_long = _peak(streamed(sc)), _peak(streamed(long))
    p_one = _peak(one_shot)
    extra_columns = (long.config.n_rows - sc.config.n_rows) * len(TELEMETRY_CHANNELS) * 8
    print(f"peaks: streamed 2 s {p_short} B, 6 s {p_long} B, one-shot 2 s {p_one} B")
    assert p_long - p_short < extra_columns / 10, (p_short, p_long, extra_columns)
    assert p_short < p_one / 4, (p_short, p_one)
