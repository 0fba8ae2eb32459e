"""Commands across processes: `jax.distributed` options, `--shard K/N`, merged summaries.

`add_distributed` gives a command `--coordinator HOST:PORT --num-processes N
--process-id K` and `start_distributed(args)` starts the runtime from them (or from what
the environment describes; `gyrojax.distributed.initialize`). For `gyrojax fit REC...
--summary OUT.csv`, `add_shard` adds `--shard K/N` (this job's share of the recordings,
for the independent jobs of a scheduler array) and `--merge PART.csv...` (the partial
summaries of the N jobs into one), and `batch_share(args, paths)` is the batch's hook:
the recordings this process fits (round-robin over the shards, then over the processes
of a distributed run) and `combine`, which puts every row back in the order of the
command line, so the summary is the one-process summary row for row.
"""

from __future__ import annotations

import argparse
import csv
import json
from dataclasses import dataclass, field


def coordinator_address(text: str) -> str:
    """An argparse `type` for `--coordinator HOST:PORT`."""
    from ..distributed import split_address

    try:
        split_address(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text


def shard_spec(text: str) -> tuple[int, int]:
    """An argparse `type` for `--shard K/N`: 0 <= K < N."""
    k, sep, n = text.partition("/")
    if not (sep and k.isdigit() and n.isdigit() and 0 <= int(k) < int(n)):
        raise argparse.ArgumentTypeError(f"expected K/N with 0 <= K < N (e.g. 0/4), got {text!r}")
    return int(k), int(n)


def add_distributed(parser) -> None:
    """`--coordinator`, `--num-processes`, `--process-id` (JAX's `jax.distributed`)."""
    from .options import int_at_least

    group = parser.add_argument_group(
        "several processes (jax.distributed)",
        "Run the same command as N cooperating processes, on one machine or several. Give "
        "all three options to each process, or none under SLURM (srun) or Open MPI "
        "(mpirun), where JAX reads them from the environment (also JAX_COORDINATOR_ADDRESS, "
        "JAX_NUM_PROCESSES, JAX_PROCESS_ID). On CPUs the processes talk over gloo (TCP).",
    )
    group.add_argument(
        "--coordinator",
        metavar="HOST:PORT",
        type=coordinator_address,
        help="address of process 0, where JAX's coordination service listens (a loopback "
        "address such as 127.0.0.1:PORT binds that address only)",
    )
    group.add_argument(
        "--num-processes", metavar="N", type=int_at_least(1), help="number of processes"
    )
    group.add_argument(
        "--process-id", metavar="K", type=int_at_least(0), help="this process, 0 ... N-1"
    )


def start_distributed(args) -> bool:
    """Start `jax.distributed` from the options (or the environment): True when on."""
    from ..distributed import initialize
    from .options import UsageError

    n, k = args.num_processes, args.process_id
    if n is not None and k is not None and k >= n:
        raise UsageError(f"--process-id {k} is not below --num-processes {n}")
    try:
        return initialize(args.coordinator, n, k)
    except ValueError as e:  # JAX could not find what the options left out
        raise UsageError(
            f"jax.distributed: {e} (give --coordinator, --num-processes and --process-id, "
            f"or launch under srun/mpirun)"
        ) from None


def add_shard(parser) -> None:
    """`--shard K/N` and `--merge PART.csv...` of `gyrojax fit --summary`."""
    parser.add_argument(
        "--shard",
        metavar="K/N",
        type=shard_spec,
        help="with --summary: fit only share K (0 ... N-1) of the recordings (every N-th, "
        "from the K-th, in command-line order) and write its partial summary; for the N "
        "jobs of a scheduler array (K = $SLURM_ARRAY_TASK_ID). Merge them with --merge",
    )
    parser.add_argument(
        "--merge",
        nargs="+",
        metavar="PART.csv",
        help="with --summary and the same RECORDING arguments as the --shard jobs: fit "
        "nothing, write the partial summaries as one, in command-line order (each "
        "recording must have exactly one row)",
    )


@dataclass
class BatchShare:
    """This process's part of a batch: which recordings it fits, and how rows come back.

    - `all_paths`: every recording of the command line, in order;
    - `paths`: the ones this process fits (none for `--merge`);
    - `parts`: the partial summaries of `--merge`;
    - `writes`: whether this process writes the summary (process 0).
    """

    all_paths: list
    paths: list
    parts: list = field(default_factory=list)
    writes: bool = True
    distributed: bool = False

    def combine(self, rows: list[dict]) -> list[dict]:
        """Every row of the share (or of the merged parts), in command-line order."""
        if self.parts:
            return merge_summaries(self.all_paths, self.parts)
        if self.distributed:
            from ..distributed import allgather_bytes

            parts = allgather_bytes(json.dumps(rows).encode())
            rows = [r for part in parts for r in json.loads(part)]
        order = {str(p): i for i, p in enumerate(self.all_paths)}
        return sorted(rows, key=lambda r: order[r["file"]])


def batch_share(args, paths: list) -> BatchShare:
    """The hook of `run_batch` (see the module docstring)."""
    from .options import UsageError

    shard, merge = getattr(args, "shard", None), getattr(args, "merge", None)
    if (shard or merge) and not args.summary:
        raise UsageError("--shard and --merge write a summary: give --summary OUT.csv")
    if merge:
        if shard:
            raise UsageError("--merge takes the parts of every shard: leave --shard out")
        return BatchShare(paths, [], parts=list(merge))
    mine = list(paths)
    if shard:
        k, n = shard
        mine = mine[k::n]
    on = start_distributed(args)
    if not on:
        return BatchShare(paths, mine)
    from ..distributed import process_count, process_index

    p, n_proc = process_index(), process_count()
    return BatchShare(paths, mine[p::n_proc], writes=p == 0, distributed=True)


def read_summary(path) -> list[dict]:
    """The rows of a summary written by `--summary` (its columns checked)."""
    from ..errors import RecordingError
    from .fit_batch import SUMMARY_COLUMNS

    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            header = tuple(reader.fieldnames or ())
            rows = list(reader)
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise RecordingError(f"{path}: cannot read the partial summary: {e}") from None
    if header != SUMMARY_COLUMNS:
        raise RecordingError(
            f"{path}: columns {','.join(header) or '(none)'} are not those of this version's "
            f"--summary ({','.join(SUMMARY_COLUMNS)})"
        )
    return rows


def merge_summaries(all_paths: list, parts: list) -> list[dict]:
    """The rows of the partial summaries `parts`, one per recording of `all_paths`, in order.

    A row for a recording not on the command line, a recording with two rows or with none
    is an error that names it (and the part files).
    """
    from ..errors import ConfigError

    order = {str(p): i for i, p in enumerate(all_paths)}
    found: dict[str, tuple] = {}
    for part in parts:
        for line, row in enumerate(read_summary(part), start=2):
            name = row["file"]
            if name not in order:
                raise ConfigError(
                    f"{part}, row {line}: {name} is not among the recordings given to --merge "
                    f"(give the same RECORDING arguments, from the same folder, as the shards)"
                )
            if name in found:
                raise ConfigError(
                    f"{part}, row {line}: {name} already has a row in {found[name][0]} "
                    f"(the same part twice, or shards of another N?)"
                )
            found[name] = (part, row)
    missing = [str(p) for p in all_paths if str(p) not in found]
    if missing:
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        raise ConfigError(
            f"{', '.join(missing[:3])}{more}: no row in the {len(parts)} partial summaries "
            f"(a shard missing or still running?)"
        )
    return [found[str(p)][1] for p in all_paths]
