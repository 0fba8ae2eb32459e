"""`DIR/reproduction.md` and a PNG per experiment, from the experiments' results.

The table lists, for every row of every figure, the paper's value, the simulated value,
the unit, and whether the row is a prediction or a match by construction (a model
constant was calibrated from that figure: the row says which), with a short note on
why the values differ. The durations each experiment used are stated beside it, so a
quick run's numbers are never mistaken for the paper's hour-long ones. Every file is
written atomically (`gyrojax.io.atomic_write_text`, `gyrojax.figures.save_figure`).
"""

from __future__ import annotations

from pathlib import Path

from gyrojax.figures import save_figure, use_agg
from gyrojax.io import atomic_write_text

from .plots import PNG_NAMES, experiment_figure
from .results import CALIBRATED, ExperimentResult, Row
from .runner import Reproduction

TITLE = "*Online compensation of phase delay error based on the phase-frequency characteristic*"


def fmt(value) -> str:
    """A table cell: 4 significant digits, small and large values in exponent form."""
    if value is None:
        return "—"
    if isinstance(value, str):
        return value
    v = float(value)
    if v == 0.0:
        return "0"
    if abs(v) >= 1e5 or abs(v) < 1e-3:
        return f"{v:.3e}"
    return f"{v:.4g}"


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def table_lines(rows: list[Row]) -> list[str]:
    """The markdown table of `rows`."""
    lines = [
        "| figure | quantity | paper | simulated | unit | status | calibrated from / note |",
        "| --- | --- | ---: | ---: | --- | --- | --- |",
    ]
    for r in rows:
        why = r.note
        if r.calibrated_from:
            why = f"**{r.calibrated_from}**" + (f"; {r.note}" if r.note else "")
        status = "**calibrated** (match by construction)" if r.status == CALIBRATED else r.status
        lines.append(
            f"| {r.figure} | {_cell(r.quantity)} | {fmt(r.paper)} | {fmt(r.simulated)} | "
            f"{r.unit} | {status} | {_cell(why)} |"
        )
    return lines


def _settings_text(result: ExperimentResult) -> str:
    skip = {
        "mode",
        "chunks_resumed",
        "settled_phi0_deg",
        "settling_time_s",
        "compensated_zro_dps",
        "compensated_bs_dph",
    }
    parts = [
        f"{k} = {fmt(v) if isinstance(v, float) else v}"
        for k, v in result.settings.items()
        if k not in skip
    ]
    return "; ".join(parts)


def reproduction_markdown(rep: Reproduction) -> str:
    """The text of `reproduction.md`."""
    rows = [row for r in rep.results.values() for row in r.rows]
    n_cal = sum(r.status == CALIBRATED for r in rows)
    lines = [
        "# Reproduction of the paper's Sec. 5 figures",
        "",
        f"Paper: {TITLE}. Simulated instrument: `gyrojax.calibration` (Table 1 with the constants "
        "`paper_calibration` derives from the paper's figures). Made by "
        f"`gyrojax reproduce{' --quick' if rep.sizes.mode == 'quick' else ''}` "
        f"({rep.sizes.mode} sizes, seed {rep.seed}).",
        "",
        f"{len(rows)} rows: {n_cal} are **calibrated** — a model constant was fitted to that "
        "very figure, so the match is by construction and tests only the simulator's "
        "consistency — and "
        f"{len(rows) - n_cal} are predictions. Bias stability and bias instability are read "
        "from the simulated records (`gyrojax.allan`), not from Eq. 17.",
        "",
    ]
    if rep.sizes.mode != "full":
        lines += [
            f"**{rep.sizes.mode.capitalize()} sizes**: the long records are shortened (ZRO "
            f"{rep.sizes.zro_record_s:g} s instead of the paper's 60 min); statistics that "
            "depend on the record length (bias stability, bias instability) are not the "
            "paper's quantities at that length. `gyrojax reproduce --out DIR` runs the "
            "paper's durations.",
            "",
        ]
    lines += table_lines(rows)
    lines += ["", "## Runs", ""]
    for r in rep.results.values():
        png = PNG_NAMES[r.name]
        lines.append(
            f"- **{r.name}** ({', '.join(r.figures)}; [{png}]({png})): {_settings_text(r)}; "
            f"computed in {r.wall_s:.0f} s"
            + (
                f" (resuming {r.settings['chunks_resumed']} chunks saved by an earlier run)"
                if r.settings.get("chunks_resumed")
                else ""
            )
        )
    lines += [
        "",
        "Calibrated constants (`gyrojax.calibration`, docs/design.md §9): loop delay from "
        "Fig. 5's φe; couplings k, d from Fig. 16's ZRO through Eq. 17; the warm-up's "
        "amplitude from Fig. 16's raw bias stability (through Fig. 18's raw ZRO tempco; its "
        "time constant chosen); the pick-off noise from Fig. 17's ARW; the "
        "sense DAC gain from Fig. 15's compensated scale factor; dτ/dT and the coupling "
        "tempcos from Fig. 18; the compensator's T_c from Fig. 13's settling time.",
        "",
    ]
    return "\n".join(lines)


def write_report(rep: Reproduction, out) -> dict[str, str]:
    """Write `reproduction.md` and the experiments' PNGs into `out`; returns the paths."""
    import matplotlib.pyplot as plt

    out = Path(out)
    use_agg()
    files = {}
    for name, result in rep.results.items():
        fig = experiment_figure(result)
        files[name] = str(save_figure(fig, out / PNG_NAMES[name]))
        plt.close(fig)
    md = out / "reproduction.md"
    atomic_write_text(md, reproduction_markdown(rep))
    files["table"] = str(md)
    return files
