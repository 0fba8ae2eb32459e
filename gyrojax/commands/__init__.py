"""The application layer: one module per `gyrojax` subcommand, plus what they share.

`options` (flags spelled once, checked before work), `inputs` (reading recordings),
`exit_codes` (the only failure -> exit-code table). Library code never imports this
package; `gyrojax.cli` is its entry point.
"""

COMMAND_MODULES = (
    "gyrojax.commands.fit",
    "gyrojax.commands.posterior",
    "gyrojax.commands.compare",
    "gyrojax.commands.simulate",
    "gyrojax.commands.design",
    "gyrojax.commands.plan",
    "gyrojax.commands.reproduce",
    "gyrojax.commands.allan",
)
"""Modules that each add one top-level subcommand, in the order `--help` lists them."""
