r"""Several cooperating processes through JAX's own distributed runtime (`jax.distributed`).

`initialize` starts the runtime once, before the first JAX computation, from explicit
arguments (`--coordinator HOST:PORT --num-processes N --process-id K`) or from what the
environment describes (`distributed_requested`: `JAX_COORDINATOR_ADDRESS`, a SLURM step
of several tasks, Open MPI; JAX auto-detects the rest). On a CPU the processes talk
through XLA's gloo collectives. `barrier`, `broadcast`, `agree` and `allgather_bytes`
are the few host-side exchanges the commands need (`jax.experimental.multihost_utils`
underneath); on one process they cost nothing. docs/design.md §14 says how the design
studies and the fit batches use them.
"""

from __future__ import annotations

import ipaddress
import os

from .errors import ConfigError

LOOPBACK_NAMES = ("localhost", "ip6-localhost")
HEARTBEAT_ENV = "GYROJAX_HEARTBEAT_TIMEOUT_S"


def distributed_requested(env=None) -> bool:
    """Whether the environment describes a multi-process job JAX can auto-detect.

    `GYROJAX_DISTRIBUTED=1` forces it, `=0` forbids it; otherwise a coordinator address
    (`JAX_COORDINATOR_ADDRESS`), a SLURM job of more than one task, or an Open MPI run
    of more than one rank.
    """
    env = os.environ if env is None else env
    forced = env.get("GYROJAX_DISTRIBUTED")
    if forced is not None:
        return forced.strip().lower() not in ("", "0", "false", "no")
    if env.get("JAX_COORDINATOR_ADDRESS"):
        return True
    if "SLURM_JOB_ID" in env and int(env.get("SLURM_NTASKS", "1") or 1) > 1:
        return True
    return int(env.get("OMPI_COMM_WORLD_SIZE", "1") or 1) > 1


def _check_slurm_step(env) -> None:
    """A SLURM job of several tasks seen outside `srun` would wait for peers forever."""
    if (
        "SLURM_JOB_ID" in env
        and "SLURM_STEP_NODELIST" not in env
        and not env.get("JAX_COORDINATOR_ADDRESS")
        and env.get("GYROJAX_DISTRIBUTED") is None
    ):
        raise ConfigError(
            f"SLURM_NTASKS={env.get('SLURM_NTASKS')} but this process is not an srun task: "
            f"launch it with `srun ...` (one process per task), or set GYROJAX_DISTRIBUTED=0 "
            f"to run it alone"
        )


def split_address(text: str) -> tuple[str, int]:
    """`HOST:PORT` (IPv6 in brackets, `[::1]:PORT`) -> (host, port); ValueError if not."""
    host, sep, port = text.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"expected HOST:PORT with a port 1-65535, got {text!r}")
    return host, int(port)


def is_loopback(host: str) -> bool:
    """Whether `host` names this machine's loopback interface (127.0.0.0/8, ::1, localhost)."""
    if host.lower() in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def is_initialized() -> bool:
    from jax._src import distributed  # `is_initialized` is not re-exported in jax 0.10

    return distributed.global_state.client is not None


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
) -> bool:
    """Start `jax.distributed` once if asked (arguments) or if `distributed_requested`.

    Arguments left None are auto-detected by JAX (SLURM, Open MPI, the `JAX_*`
    variables). `num_processes == 1` is a plain single process. A loopback coordinator
    binds its service to that address only (JAX's default binds every interface, which
    a run on one machine does not need). `GYROJAX_HEARTBEAT_TIMEOUT_S` sets how long a
    silent process may go before the others stop (JAX's default, 100 s, otherwise).
    Returns whether the runtime is on.
    """
    import jax

    if is_initialized():
        return True
    explicit = coordinator is not None or num_processes is not None or process_id is not None
    if num_processes == 1 or not (explicit or distributed_requested()):
        return False
    if not explicit:
        _check_slurm_step(os.environ)
    if "JAX_CPU_COLLECTIVES_IMPLEMENTATION" not in os.environ:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    address = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS")
    kwargs = {}
    if address:
        host, _ = split_address(address)
        kwargs["coordinator_address"] = address
        if is_loopback(host) and not os.environ.get("JAX_COORDINATOR_BIND_ADDRESS"):
            kwargs["coordinator_bind_address"] = address
    if num_processes is None and os.environ.get("JAX_NUM_PROCESSES"):
        num_processes = int(os.environ["JAX_NUM_PROCESSES"])
    if process_id is None and os.environ.get("JAX_PROCESS_ID"):
        process_id = int(os.environ["JAX_PROCESS_ID"])
    if num_processes is not None:
        kwargs["num_processes"] = num_processes
    if process_id is not None:
        kwargs["process_id"] = process_id
    if os.environ.get(HEARTBEAT_ENV):  # how soon a dead process is noticed (JAX: 100 s)
        kwargs["heartbeat_timeout_seconds"] = int(os.environ[HEARTBEAT_ENV])
    jax.distributed.initialize(**kwargs)
    return True


def process_index() -> int:
    import jax

    return jax.process_index()


def process_count() -> int:
    import jax

    return jax.process_count()


def barrier(name: str) -> None:
    """Wait until every process reaches the barrier `name` (no-op on one process)."""
    if process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def broadcast(value):
    """Process 0's `value` (a numpy array or pytree of them), on every process."""
    if process_count() == 1:
        return value
    import jax
    import numpy as np
    from jax.experimental import multihost_utils

    return jax.tree.map(np.asarray, multihost_utils.broadcast_one_to_all(value))


def agree(ok: bool) -> bool:
    """True only if `ok` on every process (so that all raise together, none hangs)."""
    if process_count() == 1:
        return bool(ok)
    import numpy as np
    from jax.experimental import multihost_utils

    flags = multihost_utils.process_allgather(np.asarray([int(bool(ok))], np.int32))
    return bool(np.all(np.asarray(flags)))


def allgather_bytes(data: bytes) -> list[bytes]:
    """Every process's `data`, in process order, on every process."""
    if process_count() == 1:
        return [data]
    import numpy as np
    from jax.experimental import multihost_utils

    sizes = np.asarray(multihost_utils.process_allgather(np.asarray([len(data)], np.int32)))
    sizes = sizes.reshape(-1)
    buf = np.zeros(max(1, int(sizes.max())), np.uint8)
    buf[: len(data)] = np.frombuffer(data, np.uint8)
    every = np.asarray(multihost_utils.process_allgather(buf))
    return [every[i, : int(n)].tobytes() for i, n in enumerate(sizes)]
