"""Bad input on every command: one clear line, a documented exit code, no output files.

The cases of the hardening trial: output paths refused before any work, options out of
range named, requests far beyond the machine refused with the estimate, frequencies at
or above Nyquist refused, ADC clipping counted, a sweep and a telemetry log of
different devices refused, and `--help`/`--version` that import no JAX.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from gyrojax.cli import main
from gyrojax.datasets import DEFAULT_SWEEP, bundled_path

SWEEP = str(bundled_path(DEFAULT_SWEEP))


def _exit_code(argv) -> tuple[int, str]:
    """(exit code, stderr) whether the command returns or argparse exits."""
    try:
        return main(argv), ""
    except SystemExit as e:  # argparse refuses an option before anything runs
        return int(e.code), ""


@pytest.mark.parametrize(
    "argv_of",
    [
        lambda d: ["fit", "--json", str(d)],
        lambda d: ["fit", "--plot", str(d / "no" / "such" / "folder" / "x.png")],
        lambda d: ["fit", "--plot", str(d / "x.txt")],
        lambda d: ["posterior", "--chain", str(d)],
        lambda d: ["posterior", "--json", str(d)],
        lambda d: ["compare", "--plot", str(d)],
        lambda d: ["simulate", "sweep", "--out", str(d)],
        lambda d: ["simulate", "closed-loop", "--out", str(d / "missing" / "x")],
    ],
    ids=["fit-json-dir", "fit-plot-missing", "fit-plot-suffix", "posterior-chain-dir",
         "posterior-json-dir", "compare-plot-dir", "sweep-out-dir", "closed-loop-missing"],
)  # fmt: skip
def test_output_paths_are_refused_before_any_work(tmp_path, capsys, argv_of):
    """Refused by argparse (exit 2, the path named), so no fit or simulation ever starts."""
    argv = argv_of(tmp_path)
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "error:" in err and str(tmp_path) in err
    assert sorted(p.name for p in tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "argv, option",
    [
        (["posterior", "--seed", "-1"], "--seed"),
        (["compare", "--seed", "-1"], "--seed"),
        (["compare", "--walkers", "1"], "--walkers"),
        (["posterior", "--steps", "3"], "--steps"),
        (["fit", "--max-steps", "0"], "--max-steps"),
        (["simulate", "closed-loop", "--duration-s", "nan", "--out", "x"], "--duration-s"),
    ],
)
def test_options_out_of_range_are_named(capsys, argv, option):
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    assert option in capsys.readouterr().err


def test_a_sweep_beyond_memory_is_refused_with_the_estimate(tmp_path, capsys):
    code = main(["simulate", "sweep", "--duration-s", "100000", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert code == 2 and "GiB" in err and "20,000,000,000 controller steps" in err
    assert not list(tmp_path.iterdir())


def test_a_stimulus_above_nyquist_is_refused(tmp_path, capsys):
    code = main(["simulate", "sweep", "--f-hz", "150000", "--out", str(tmp_path / "x")])
    assert code == 2 and "Nyquist" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_adc_clipping_is_counted(tmp_path, capsys):
    """A drive far too strong for the 20-bit ADC clips as the converter does, and says so."""
    argv = ["simulate", "sweep", "--amplitude", "1000", "--duration-s", "1", "--no-noise"]
    assert main([*argv, "--out", str(tmp_path / "x")]) == 0
    err = capsys.readouterr().err
    assert "ADC samples clipped at the 20-bit full scale" in err


@pytest.mark.slow
def test_compare_refuses_a_sweep_of_another_device(tmp_path, capsys):
    """A 12 kHz sweep against the 3.4 kHz telemetry: refused before any sampling."""
    stem = tmp_path / "other"
    argv = ["simulate", "sweep", "--f-hz", "12000", "--q", "5000", "--duration-s", "2"]
    argv += ["--loop-delay-s", "2e-6"]
    assert main([*argv, "--out", str(stem)]) == 0
    capsys.readouterr()
    code = main(["compare", "--sweep", str(stem) + ".csv", "--progress"])
    err = capsys.readouterr().err
    assert code == 2 and "not of one device" in err and "online_paper" in err


def test_help_and_version_import_no_jax():
    """`--help` must be instant: it may not import JAX (or the fitting package)."""
    code = (
        "import sys\n"
        "from gyrojax.cli import build_parser\n"
        "build_parser().format_help()\n"
        "assert 'jax' not in sys.modules and 'fitting' not in sys.modules, "
        "sorted(m for m in sys.modules if m.startswith(('jax', 'fitting')))\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
    out = subprocess.run(
        [sys.executable, "-m", "gyrojax.cli", "--version"], capture_output=True, text=True
    )
    assert out.returncode == 0 and out.stdout.startswith("gyrojax ")


def test_unmapped_exceptions_keep_their_traceback(monkeypatch):
    """Only typed failures become exit codes; a bug is not disguised as one."""
    import gyrojax.commands.fit as fit_command

    def boom(args):
        raise RuntimeError("a bug")

    monkeypatch.setattr(fit_command, "run", boom)
    with pytest.raises(RuntimeError, match="a bug"):
        main(["fit", SWEEP])


def test_compare_verdict_uses_the_most_complete_comparison():
    """With draws the closed-loop predictive decides (it includes the delay drift); the
    bias-corrected z, which assumes a constant delay, is quoted beside it."""
    from gyrojax.commands.compare import verdict

    drifting = {"corrected_z_score": -6.16, "posterior_predictive": {"z_score": -0.32}}
    assert verdict(drifting).startswith("verdict: CONSISTENT")
    assert "bias-corrected z = -6.16" in verdict(drifting)
    assert verdict({**drifting, "posterior_predictive": None}).startswith("verdict: INCONSISTENT")
    assert verdict({"corrected_z_score": 1.0, "posterior_predictive": None}).startswith(
        "verdict: CONSISTENT"
    )


@pytest.mark.slow
def test_import_fitting_is_lazy():
    """`import fitting` loads no JAX, emcee or h5py: its public names load on first use,
    and a name used gives the object of its module (with float64 on)."""
    code = (
        "import sys\n"
        "import fitting\n"
        "heavy = [m for m in ('jax', 'emcee', 'h5py', 'matplotlib') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
        "from fitting.sweep.fit import fit_sweep\n"
        "assert fitting.fit_sweep is fit_sweep\n"
        "import jax\n"
        "assert jax.config.jax_enable_x64\n"
        "assert 'emcee' not in sys.modules, 'a least-squares fit imported emcee'\n"
        "assert sorted(fitting.__all__) == sorted(set(fitting.__all__))\n"
        "for name in fitting.__all__:\n"
        "    getattr(fitting, name)\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=300)
