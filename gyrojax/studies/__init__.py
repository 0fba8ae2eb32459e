"""Design studies of the online phase-delay compensator: batched, sharded, resumable.

A study (`Study`, `load_study`) maps bias, noise, settling and leakage over the
compensator's settings and a production spread of devices. `run_study` runs it as
`vmap`ped closed-loop batches sharded over every device, in saved, resumable chunks, and
returns an `xarray.Dataset`; `recommend` names the best setting, with why, and the
Pareto front; `refine` improves it by forward-mode gradient steps.

Modules: `study` (TOML), `devices`, `batch`, `metrics`, `sharding`, `store`, `runner`,
`results`, `recommend`, `plots`, `refine`, `report`. `import gyrojax.studies` imports no
JAX; `run_study`, `write_report`, `refine_recommended`, `read_dataset`, `per_setting` and
`refine_problem` load on first use.

docs/design.md §14.
"""

from .study import Axis as Axis
from .study import Objective as Objective
from .study import RefineSpec as RefineSpec
from .study import Study as Study
from .study import Tolerances as Tolerances
from .study import load_study as load_study
from .study import quick_study as quick_study
from .study import static_groups as static_groups

_LAZY = {
    "run_study": "runner",
    "StudyRun": "runner",
    "per_setting": "recommend",
    "write_report": "report",
    "refine_recommended": "report",
    "read_dataset": "results",
    "refine_problem": "refine",
}


def __getattr__(name):
    """The JAX-side names (`run_study`, ...), imported on first use."""
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
