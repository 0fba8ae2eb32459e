"""The steady-state formulas of `gyrojax.analytic` against independent evaluations.

Each closed form is checked against something computed another way: the complex transfer
function (Eqs. 4, 5), a root finder on Eq. 5 (Eqs. 8–10), a numerical projection over
one period (Eqs. 17, 27), the Poisson (aliasing) sum of the continuous plant and
`scipy.signal.freqz` of the scipy-built discretisation (sampled response).
"""

import jax
import numpy as np
import pytest
import scipy.optimize
import scipy.signal
from helpers import PAPER_FS_HZ, paper_device, plant_transfer_function, scipy_discretize

import gyrojax
from gyrojax import analytic
from gyrojax.params import PAPER_FX_HZ, PAPER_MASS_KG, PAPER_QX

FX, QX, FS = PAPER_FX_HZ, PAPER_QX, PAPER_FS_HZ
EPS = np.finfo(np.float64).eps


def _G(f, fx=FX, Q=QX, m=1.0):
    """Eq. 2 at $s = j\\omega$, complex."""
    w, wx = 2 * np.pi * f, 2 * np.pi * fx
    return (1 / m) / (wx**2 - w**2 + 1j * w * wx / Q)


FREQS = np.concatenate([[0.0, 1.0, 3000.0], FX + np.linspace(-2, 2, 41), [3516.88, 2e4]])


def test_gain_and_phase_match_transfer_function():
    # |G| and angle G computed by numpy's complex arithmetic: a few eps relative, and
    # angles to ~1e-13 degrees (atan2 of exact inputs); 1e-12 for both.
    np.testing.assert_allclose(
        analytic.resonator_gain(FREQS, FX, QX, PAPER_MASS_KG),
        np.abs(_G(FREQS, m=PAPER_MASS_KG)),
        rtol=1e-12,
    )
    np.testing.assert_allclose(
        analytic.resonator_phase_deg(FREQS, FX, QX), np.degrees(np.angle(_G(FREQS))), atol=1e-12
    )


def test_phase_matches_paper_eq5_branches():
    # Eq. 5 exactly as printed: -arctan(...) below resonance, -(180 - arctan(...)) above.
    wx = 2 * np.pi * FX
    for f in FREQS[(FREQS > 0) & (FREQS != FX)]:
        wd = 2 * np.pi * f
        if wd <= wx:
            paper = -np.degrees(np.arctan(wx * wd / (QX * (wx**2 - wd**2))))
        else:
            paper = -(180.0 - np.degrees(np.arctan(wx * wd / (QX * (wd**2 - wx**2)))))
        # The printed form's wx^2 - wd^2 cancels: relative error ~ eps fx / (2|fx - f|),
        # moving the phase by at most half that in radians; 10x margin plus 1e-13 deg.
        tol = 10 * np.degrees(0.5 * EPS * FX / (2 * abs(FX - f))) + 1e-13
        assert analytic.resonator_phase_deg(f, FX, QX) == pytest.approx(paper, abs=tol)
    assert analytic.resonator_phase_deg(FX, FX, QX) == pytest.approx(-90.0, abs=1e-12)
    assert analytic.resonator_phase_deg(0.0, FX, QX) == 0.0


PHASE_DELAYS = [-20.0, -5.56, -0.3, 0.0, 4.0]


def _brentq_lock(phase_delay_deg):
    """Root of Eq. 6, phi_x*(f) + phi_e = -90 deg, bracketed within +-1 bandwidth of fx."""
    g = lambda f: analytic.resonator_phase_deg(f, FX, QX) + phase_delay_deg + 90.0
    return scipy.optimize.brentq(g, FX - 2.0, FX + 2.0, xtol=1e-13, rtol=4 * EPS)


@pytest.mark.parametrize("phase_delay", PHASE_DELAYS)
def test_locked_frequency_solves_eq5(phase_delay):
    # brentq to xtol 1e-13 Hz on a function whose round-off near the root is ~1e-13
    # degrees (slope 2Q/f = 270 deg/Hz): the root is good to ~1e-12 Hz. Tolerance 1e-10 Hz.
    fd = analytic.locked_drive_frequency_hz(FX, QX, phase_delay)
    assert fd == pytest.approx(_brentq_lock(phase_delay), abs=1e-10)
    # The sign: a lag (phi_e < 0) locks below resonance, a lead above.
    assert np.sign(FX - fd) == -np.sign(phase_delay)
    # Eq. 9 is fx - fd, computed without cancellation: agreement to round-off of fd.
    df = analytic.drive_frequency_offset_hz(FX, QX, phase_delay)
    assert df == pytest.approx(FX - _brentq_lock(phase_delay), abs=1e-10)


@pytest.mark.parametrize("phase_delay", [-20.0, -5.56, -0.3, 4.0])
def test_locked_frequency_matches_paper_eq8_with_dimension_fixed(phase_delay):
    # Eq. 8 as printed has omega_x^2 under the root next to the dimensionless
    # (2 Q cot phi_e)^2; the consistent form carries the factor omega_x outside. For a
    # lead the other root of the quadratic is the physical one (+ sign).
    c = 2 * QX / np.tan(np.radians(phase_delay))
    sign = -1.0 if phase_delay < 0 else 1.0
    wd = 2 * np.pi * FX * (1 + sign * np.sqrt(1 + c**2)) / c
    fd = analytic.locked_drive_frequency_hz(FX, QX, phase_delay)
    # Cancellation in 1 - sqrt(1 + c^2) (c ~ 1.7e5) costs ~ eps c relative in the printed
    # form: 4e-11 relative, 1.3e-7 Hz; tolerance 1e-6 Hz.
    assert wd / (2 * np.pi) == pytest.approx(fd, abs=1e-6)


def test_paper_drive_frequency_offset():
    # phi_e = -5.56 deg: the first-order form -fx tan(phi_e) / (2Q) is 20.58 mHz, the exact
    # form differs by O(r^2 fx) = fx tan^2/(8Q^2) ~ 6e-8 Hz.
    df = analytic.drive_frequency_offset_hz(FX, QX, -5.56)
    first = -FX * np.tan(np.radians(-5.56)) / (2 * QX)
    assert df == pytest.approx(first, abs=1e-7)
    assert round(df * 1e3, 2) == 20.58  # mHz


@pytest.mark.parametrize("phase_delay", PHASE_DELAYS)
def test_locked_amplitude_gain_is_eq4_at_the_lock(phase_delay):
    # Eq. 10 against Eq. 4 evaluated at the brentq lock frequency (error 1e-12 Hz, slope
    # of |G| ~ Q/f relative per Hz at most: ~3e-12 relative), and against the identity
    # A_g = cos(phi_e) Q / (m wx wd). Tolerance 1e-10 relative.
    m = PAPER_MASS_KG
    got = analytic.locked_amplitude_gain(FX, QX, phase_delay, m)
    np.testing.assert_allclose(
        got, analytic.resonator_gain(_brentq_lock(phase_delay), FX, QX, m), rtol=1e-10
    )
    fd = analytic.locked_drive_frequency_hz(FX, QX, phase_delay)
    ident = np.cos(np.radians(phase_delay)) * QX / (m * (2 * np.pi) ** 2 * FX * fd)
    np.testing.assert_allclose(got, ident, rtol=1e-10)


def test_lock_with_frequency_dependent_delay():
    # Self-consistent lock phi_x*(f) + phi_e(f) = -90 for a pure delay, solved by brentq.
    dev = paper_device()
    tau = float(dev.loop_delay_s)
    g = lambda f: (
        analytic.resonator_phase_deg(f, FX, QX) + gyrojax.phase_delay_deg(f, tau, FS) + 90.0
    )
    root = scipy.optimize.brentq(g, FX - 2.0, FX + 2.0, xtol=1e-13, rtol=4 * EPS)
    got = analytic.locked_drive_frequency_for_delay_hz(FX, QX, tau, FS)
    assert got == pytest.approx(root, abs=1e-10)
    # It differs from Eq. 8 at the fixed phi_e(fx) = -5.56 deg by
    # d(fd)/d(phi_e) * 360 (tau + Ts/2) * 20.6 mHz ~ 3.7 mHz/deg * 3.3e-5 deg ~ 1e-7 Hz.
    at_fx = analytic.locked_drive_frequency_hz(FX, QX, -5.56)
    assert 0 < abs(got - at_fx) < 1e-6


def test_paper_loop_delay():
    # docs/design.md §3: phi_e = -5.56 deg at 3436.88 Hz and 200 kHz is tau = 1.994 us
    # (printed to 4 digits: within 5e-4 us), and phase_delay_deg inverts it exactly.
    tau = gyrojax.loop_delay_from_phase(-5.56, FX, FS)
    assert abs(tau - 1.994e-6) < 0.5e-9
    assert gyrojax.phase_delay_deg(FX, tau, FS) == pytest.approx(-5.56, abs=1e-13)
    assert float(paper_device().loop_delay_s) == pytest.approx(tau, rel=1e-15)


def test_compensator_residual_phase_table1():
    # Independent evaluation: the angle of the complex G at fr = fd + 80 Hz, plus 180 deg,
    # and the small-angle form eps ~ fx / (2 Q dfr) rad (relative error O(dfr/fx) = 2%).
    fd = analytic.locked_drive_frequency_hz(FX, QX, -5.56)
    eps_deg = analytic.compensator_residual_phase_deg(fd, 80.0, FX, QX)
    direct = np.degrees(np.angle(_G(fd + 80.0))) + 180.0
    assert eps_deg == pytest.approx(direct, abs=1e-12)
    assert eps_deg == pytest.approx(np.degrees(FX / (2 * QX * 80.0)), rel=0.03)
    assert round(eps_deg, 2) == 0.15  # docs/design.md §4: "≈ +0.15° for Table 1"
    assert eps_deg == pytest.approx(0.15317, abs=1e-5)


@pytest.mark.slow
def test_compensator_fixed_point_nulls_reference_demodulation():
    # At phi0* = phi_e(fr) + eps the reference demodulation of Eq. 27 with
    # phi_r = phi_e(fr) + phi_r* (Eq. 25) vanishes; and phi0* = phi_r - 180 deg.
    dev = paper_device()
    tau = float(dev.loop_delay_s)
    fd = analytic.locked_drive_frequency_for_delay_hz(FX, QX, tau, FS)
    phi0 = analytic.compensator_fixed_point_deg(fd, 80.0, FX, QX, tau, FS)
    fr = fd + 80.0
    phi_r = gyrojax.phase_delay_deg(fr, tau, FS) + analytic.resonator_phase_deg(fr, FX, QX)
    assert phi0 == pytest.approx(phi_r + 180.0, abs=1e-12)
    assert abs(analytic.reference_demodulation(1.0, 1.0, phi_r, phi0)) < 1e-15
    # Table 1 numbers quoted in the docstring.
    assert gyrojax.phase_delay_deg(fr, tau, FS) == pytest.approx(-5.6894, abs=1e-4)
    assert phi0 == pytest.approx(-5.5362, abs=1e-4)
    # The sampled chain's exact fixed point differs by the aliasing term (< 1e-4 deg).
    sampled = float(analytic.sampled_compensator_fixed_point_deg(fd, 80.0, dev, FS))
    assert sampled == pytest.approx(phi0, abs=1e-4)


def test_reference_demodulation_is_the_dc_of_the_mixer():
    # Mean over whole periods of K_d A_r sin(wt + phi_r) cos(wt + phi0), 64 samples per
    # period: exact for a trig polynomial of degree 2 up to round-off (1e-15).
    t = np.arange(64) / 64.0
    for phi_r, phi0 in [(-185.3, -5.4), (10.0, 70.0), (-90.0, 0.0)]:
        prod = 2.5 * 0.7 * np.sin(2 * np.pi * t + np.radians(phi_r))
        prod = prod * np.cos(2 * np.pi * t + np.radians(phi0))
        assert analytic.reference_demodulation(0.7, 2.5, phi_r, phi0) == pytest.approx(
            np.mean(prod), abs=1e-14
        )


def test_ftr_rate_output_matches_projection_of_eq13():
    # FTR nulls F_y + K_vf (V_Omega sin(psi) + V_Q cos(psi)) (Eq. 14), psi = wd t + phi_DA:
    # V_Omega = -(2/K_vf) <F_y sin(psi)> over a period, with F_y from Eq. 13 term by term.
    # 256 samples of a degree-2 trig polynomial: exact up to round-off (~1e-15 relative).
    m_y, A_x, fd, K = PAPER_MASS_KG, 5e-6, FX - 0.02, 3.0e-7
    kxy, cxy, omega = 2.1e-3, 4.0e-9, np.radians(10.0)
    psi = 2 * np.pi * np.arange(256) / 256 + 0.37  # phi_DA drops out
    wd = 2 * np.pi * fd
    for phi_x in [-90.0, -84.44, -95.0]:
        ph = np.radians(phi_x)
        F_omega = -2 * m_y * omega * A_x * wd * np.cos(psi + ph)
        F_i = cxy * A_x * wd * np.cos(psi + ph)
        F_q = kxy * A_x * np.sin(psi + ph)
        proj = lambda F: -2.0 / K * np.mean(F * np.sin(psi))
        got = analytic.ftr_rate_output(omega, A_x, fd, phi_x, kxy, cxy, K, m_y)
        scale = abs(proj(F_omega)) + abs(proj(F_q)) + abs(proj(F_i))
        for term, F in [(got.coriolis, F_omega), (got.quadrature, F_q), (got.in_phase, F_i)]:
            assert abs(term - proj(F)) < 1e-13 * scale
        assert abs(got.total - proj(F_omega + F_i + F_q)) < 1e-13 * scale
    # At phi_x* = -90 deg the quadrature does not leak and the scale factor is 2 m A wd.
    at = analytic.ftr_rate_output(omega, A_x, fd, -90.0, kxy, cxy, K, m_y)
    assert abs(at.quadrature) < 1e-15 * abs(at.coriolis)
    assert at.coriolis == pytest.approx(2 * m_y * A_x * wd * omega / K, rel=1e-14)


def _poisson_sampled_response(f, f_hz, Q, tau, fs, n_alias=20000):
    """$H = \\frac{1-e^{-j\\omega T}}{T}\\sum_n G(j\\omega_n)e^{-j\\omega_n\\tau}/(j\\omega_n)$.

    Terms fall off as $n^{-3}$; truncating at |n| = 2e4 leaves ~1e-13 relative.
    """
    T = 1.0 / fs
    n = np.arange(-n_alias, n_alias + 1)
    wn = 2 * np.pi * (f + n * fs)
    wx = 2 * np.pi * f_hz
    G = 1.0 / (wx**2 - wn**2 + 1j * wn * wx / Q)
    return (1 - np.exp(-2j * np.pi * f * T)) / T * np.sum(G * np.exp(-1j * wn * tau) / (1j * wn))


@pytest.mark.parametrize("tau_samples", [0.0, 0.3988, 2.999, 7.5])
def test_sampled_response_matches_scipy_freqz_and_poisson_sum(tau_samples):
    # Oracle 1: scipy.signal.freqz of the transfer function built from scipy's expm (the
    # same rational function in other arithmetic): round-off in the denominator
    # 1 - tr z^-1 + det z^-2 near its pole (|z - p| ~ wx/2Q Ts ~ 1e-5 of |z|) costs
    # ~eps / 1e-5 ~ 1e-11 relative; tolerance 1e-9.
    # Oracle 2: the Poisson sum of the continuous plant with the held, delayed input,
    # which shares no code with the discretisation; truncation 1e-13, summation
    # round-off ~sqrt(4e4) eps |largest term| ~ 1e-12; tolerance 1e-9.
    dev = paper_device(loop_delay_s=tau_samples / FS)
    freqs = np.array([100.0, FX - 1.0, FX - 0.02, FX, FX + 0.3, FX + 80.0, 2e4])
    H = np.asarray(analytic.sampled_drive_response(freqs, dev, FS))
    b, a = plant_transfer_function(*scipy_discretize(FX, QX, tau_samples / FS, FS))
    _, H_freqz = scipy.signal.freqz(b, a, worN=freqs, fs=FS)
    H_poisson = np.array(
        [_poisson_sampled_response(f, FX, QX, tau_samples / FS, FS) for f in freqs]
    )
    np.testing.assert_allclose(H, H_freqz, rtol=1e-9)
    np.testing.assert_allclose(H, H_poisson, rtol=1e-9)


def test_sampled_vs_continuous_phase_difference_is_tiny():
    # The aliasing difference quoted in the docstring of `sampled_drive_response`
    # (values measured: 3e-9 deg at fx, 1.5e-7 deg at fx - 0.9 Hz, 1.8e-5 deg at +-100 Hz,
    # 0.06 deg at 20 kHz); bounds at ~3x those.
    dev = paper_device()

    def diff(f):
        return abs(
            float(
                analytic.sampled_phase_deg(f, dev, FS) - analytic.continuous_phase_deg(f, dev, FS)
            )
        )

    assert diff(FX) < 1e-8
    assert max(diff(FX + d) for d in (-1.0, -0.2, 0.2, 1.0)) < 1e-6
    assert max(diff(FX + d) for d in (-100.0, 100.0)) < 6e-5
    assert diff(2e4) < 0.2
    # Magnitude: the ZOH's sinc(pi f / fs) = 1 - 4.9e-4 times Eq. 4, to the aliasing
    # level (relative 1e-6 at resonance, measured 2e-8).
    x = np.pi * FX / FS
    ratio = float(np.abs(analytic.sampled_drive_response(FX, dev, FS))) / analytic.resonator_gain(
        FX, FX, QX
    )
    assert ratio == pytest.approx(np.sin(x) / x, rel=1e-6)


def test_formulas_are_jax_traceable():
    # The same functions under jit and grad (numpy inputs give numpy, jax arrays jax):
    # d(fx - fd)/d(phi_e) at phi_e = 0 is -fx pi / (360 Q) per degree, exactly.
    g = jax.grad(lambda p: analytic.drive_frequency_offset_hz(FX, QX, p))(0.0)
    assert float(g) == pytest.approx(-FX * np.pi / (360.0 * QX), rel=1e-14)
    jitted = jax.jit(analytic.resonator_phase_deg)(FX - 0.1, FX, QX)
    assert float(jitted) == pytest.approx(analytic.resonator_phase_deg(FX - 0.1, FX, QX), abs=1e-12)
    assert isinstance(analytic.resonator_phase_deg(FX, FX, QX), np.floating | float)
