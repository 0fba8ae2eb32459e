"""The XLA:CPU compiler flags gyrojax sets in `XLA_FLAGS` on import, before JAX starts.

XLA reads `XLA_FLAGS` once, when its CPU backend starts; set later, a flag changes nothing
in this process (its subprocesses inherit it). A flag the caller already names is left as
given, and `GYROJAX_XLA_FLAGS=0` sets none. Why these flags: docs/design.md §7.
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping
from importlib import metadata

CPU_FLAGS = ("--xla_cpu_use_fusion_emitters=false",)
"""XLA:CPU's classic elemental emitters in place of its MLIR fusion emitters: the same
arithmetic, compiled in a third to a half less time (docs/design.md §7)."""

JAXLIB_SERIES = "0.10."
"""The jaxlib releases these flags are known to: XLA aborts on a flag it does not know, so
another jaxlib gets none."""


def apply_cpu_flags(environ: MutableMapping[str, str] | None = None) -> str:
    """Add `CPU_FLAGS` to `environ["XLA_FLAGS"]` (default `os.environ`); returns the flags.

    A flag whose name `XLA_FLAGS` already holds keeps the caller's value; nothing is added
    where `GYROJAX_XLA_FLAGS` is `0` or jaxlib is not of `JAXLIB_SERIES`.
    """
    env = os.environ if environ is None else environ
    flags = env.get("XLA_FLAGS", "")
    if env.get("GYROJAX_XLA_FLAGS", "1") == "0" or not _known_jaxlib():
        return flags
    given = {f.split("=", 1)[0] for f in flags.split()}
    added = [f for f in CPU_FLAGS if f.split("=", 1)[0] not in given]
    if added:
        flags = " ".join([flags, *added]).strip()
        env["XLA_FLAGS"] = flags
    return flags


def _known_jaxlib() -> bool:
    try:
        return metadata.version("jaxlib").startswith(JAXLIB_SERIES)
    except metadata.PackageNotFoundError:
        return False
