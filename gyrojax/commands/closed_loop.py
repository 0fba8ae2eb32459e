"""`gyrojax simulate closed-loop`: the closed-loop simulation command.

Placeholder owned by the closed-loop engineer; replaced by issue #3.
"""

from __future__ import annotations


def register(subparsers) -> None:
    """Add `closed-loop` to the `simulate` subcommands (nothing yet: issue #3)."""
