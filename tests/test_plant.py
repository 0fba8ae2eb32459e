"""Exact delayed-ZOH discretisation (`gyrojax.plant`) against independent oracles.

Oracles: the closed-form exponential of a damped oscillator; `scipy.linalg.expm` and
`scipy.linalg.expm_frechet` of the Van Loan matrix built here; `scipy.integrate.solve_ivp`
of the delayed held input over one step; central finite differences.

Comparisons of 2-state drive-mode matrices are made in the balanced coordinates
$[x, \\dot x/\\omega]$ (and $[x, \\dot x/\\omega_x, y, \\dot y/\\omega_y]$ for the resonator):
there every entry is O(1) and a normwise relative error measures digits lost.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
from helpers import PAPER_FS_HZ, drive_matrices_np, paper_device

import gyrojax
from gyrojax import plant

TS = 1.0 / PAPER_FS_HZ
EPS = np.finfo(np.float64).eps
ALPHAS = (0.0, 0.3, 0.999)


def _scale(omegas):
    """$D = \\mathrm{diag}(1, \\omega, ...)$: $D^{-1}XD$ is O(1) for the oscillator blocks."""
    return np.diag(np.concatenate([[1.0, w] for w in omegas]))


def _balanced_err(X, Y, D, Du=None):
    """Normwise relative error of $D^{-1}XD_u$ vs $D^{-1}YD_u$ (state and input scaled)."""
    Du = np.eye(np.shape(X)[1]) if Du is None else Du
    Dinv = np.linalg.inv(D)
    a = Dinv @ np.asarray(X) @ Du
    b = Dinv @ np.asarray(Y) @ Du
    return np.max(np.abs(a - b)) / np.max(np.abs(b))


def _scipy_delayed_zoh(A, B, alpha):
    """$(A_d, \\Gamma_0, \\Gamma_1)$ from scipy's expm of the Van Loan matrix, written here."""
    n, m = B.shape

    def vl(t):
        M = np.zeros((n + m, n + m))
        M[:n, :n], M[:n, n:] = A * t, B * t
        E = scipy.linalg.expm(M)
        return E[:n, :n], E[:n, n:]

    Phi0, G0 = vl((1 - alpha) * TS)
    _, G1 = vl(alpha * TS)
    return scipy.linalg.expm(A * TS), G0, Phi0 @ G1


def test_ad_matches_damped_oscillator_closed_form():
    # $e^{AT}$ of $\ddot x + 2\sigma\dot x + \omega^2 x$ in closed form, $\omega_1 =
    # \sqrt{\omega^2-\sigma^2}$. Each entry is a few float64 operations: ~4 eps relative.
    # Balanced expm is backward stable, so ~10 eps; 1e-14 allows both with margin.
    # (Before balancing, jax's expm lost 9 digits in Ad[0, 1]: 1e-9 relative.)
    dev = paper_device()
    w = 2 * np.pi * float(dev.f_hz)
    s = w / (2 * float(dev.Q))
    w1 = np.sqrt(w**2 - s**2)
    c, sn, e = np.cos(w1 * TS), np.sin(w1 * TS), np.exp(-s * TS)
    exact = e * np.array([[c + s / w1 * sn, sn / w1], [-(w**2) / w1 * sn, c - s / w1 * sn]])
    got, _ = plant.discretize_drive_mode(dev, PAPER_FS_HZ)
    np.testing.assert_allclose(np.asarray(got.Ad), exact, rtol=1e-14, atol=0)


@pytest.mark.parametrize("alpha", ALPHAS)
def test_discretize_matches_scipy_van_loan_drive_mode(alpha):
    # Both sides are backward-stable exponentials of the same matrix: agreement to a few
    # eps per entry (elementwise, every entry is nonzero here); 1e-13 = 450 eps.
    dev = paper_device()
    A, B = drive_matrices_np(float(dev.f_hz), float(dev.Q))
    Ad, G0, G1 = _scipy_delayed_zoh(A, B, alpha)
    got = plant.discretize(jnp.asarray(A), jnp.asarray(B), TS, alpha)
    np.testing.assert_allclose(np.asarray(got.Ad), Ad, rtol=1e-13, atol=0)
    np.testing.assert_allclose(np.asarray(got.gamma0), G0, rtol=1e-13, atol=0)
    if alpha > 0:
        np.testing.assert_allclose(np.asarray(got.gamma1), G1, rtol=1e-13, atol=0)
    else:
        assert np.all(np.asarray(got.gamma1) == 0.0)


@pytest.mark.parametrize("alpha", ALPHAS)
def test_discretize_matches_scipy_van_loan_coupled_resonator(alpha):
    # Two modes with every coupling on: in balanced coordinates the matrices are O(1), so
    # a normwise 1e-13 (450 eps) bounds the digits lost by either exponential.
    res = gyrojax.Resonator(kxy=3e4, kyx=-2e4, dxy=0.7, dyx=-0.4)
    A0, _, B = (np.asarray(m) for m in plant.resonator_matrices(res))
    wx, wy = 2 * np.pi * float(res.fx_hz), 2 * np.pi * float(res.fy_hz)
    D = _scale([wx, wy])
    Du = np.diag([wx**2, wy**2]) / TS  # force per unit mass giving O(1) displacement per step
    Ad, G0, G1 = _scipy_delayed_zoh(A0, B, alpha)
    got = plant.discretize(jnp.asarray(A0), jnp.asarray(B), TS, alpha)
    assert _balanced_err(got.Ad, Ad, D) < 1e-13
    assert _balanced_err(got.gamma0, G0, D, Du) < 1e-13
    if alpha > 0:
        assert _balanced_err(got.gamma1, G1, D, Du) < 1e-13


@pytest.mark.parametrize("alpha", ALPHAS)
def test_one_step_matches_direct_integration(alpha):
    # s_{k+1} = Ad s_k + G1 u_prev + G0 u_cur against DOP853 on the held input: u_prev for
    # the first alpha*Ts, u_cur for the rest. rtol 1e-13 per segment with atol scaled to
    # each component; two segments of a smooth 2-state ODE give a global error of a few
    # rtol, so 1e-11 relative (in balanced coordinates) leaves a 10x margin.
    dev = paper_device()
    w = 2 * np.pi * float(dev.f_hz)
    A, B = drive_matrices_np(float(dev.f_hz), float(dev.Q))
    s0 = np.array([1e-6, -0.6e-6 * w])
    u_prev, u_cur = 0.8e-6 * w**2, -1.3e-6 * w**2
    rhs = lambda u: lambda t, s: A @ s + B[:, 0] * u
    kw = dict(method="DOP853", rtol=1e-13, atol=[1e-22, 1e-22 * w])
    s = s0
    if alpha > 0:
        s = scipy.integrate.solve_ivp(rhs(u_prev), (0, alpha * TS), s, **kw).y[:, -1]
    s = scipy.integrate.solve_ivp(rhs(u_cur), (alpha * TS, TS), s, **kw).y[:, -1]
    p = plant.discretize(jnp.asarray(A), jnp.asarray(B), TS, alpha)
    got = np.asarray(p.Ad @ s0 + p.gamma1[:, 0] * u_prev + p.gamma0[:, 0] * u_cur)
    err = np.abs(got - s) / np.array([1.0, w])
    assert np.max(err) / np.max(np.abs(s) / np.array([1.0, w])) < 1e-11


@pytest.mark.parametrize("eps_alpha", [1e-5, 1e-8])
def test_continuous_at_integer_sample_boundary(eps_alpha):
    # (d, alpha = 1 - e) must approach (d + 1, alpha = 0): Gamma1(1-e) -> Gamma0(0) and
    # Gamma0(1-e) -> 0 = Gamma1(0), both linearly in e. To first order
    # Gamma0(1-e) = e Ts B, and Gamma1(1-e) = e^{A e Ts} (Gamma0(0) - e Ts e^{A Ts} B)
    # = Gamma0(0) + e Ts [(e^{A Ts} - I) B - e^{A Ts} B] = Gamma0(0) - e Ts B (using
    # A Gamma0(0) = (e^{A Ts} - I) B). Check the O(e) coefficient to relative e (the next
    # term is O(e^2 Ts^2 |A|) ~ e) plus round-off (eps |Gamma| / (e Ts |B|) = eps / e);
    # tolerance 10 (e + eps/e).
    dev = paper_device()
    A, B = plant.drive_mode_matrices(dev)
    near = plant.discretize(A, B, TS, 1.0 - eps_alpha)
    at = plant.discretize(A, B, TS, 0.0)
    w = 2 * np.pi * float(dev.f_hz)
    D = _scale([w])
    tol = 10 * (eps_alpha + EPS / eps_alpha)
    lead0 = eps_alpha * TS * np.asarray(B)
    lead1 = -lead0
    assert _balanced_err(near.gamma0, lead0, D) < tol
    assert _balanced_err(np.asarray(near.gamma1) - np.asarray(at.gamma0), lead1, D) < tol
    np.testing.assert_array_equal(np.asarray(at.gamma1), 0.0)


def test_split_delay_boundary_and_derivative():
    # tau = 3 Ts - tiny is (2, ~1); 3 Ts + tiny is (3, ~0); d/dtau alpha = fs exactly.
    d, a = plant.split_delay(3 * TS * (1 - 1e-12), PAPER_FS_HZ)
    assert int(d) == 2 and 1 - float(a) < 1e-10
    d, a = plant.split_delay(3 * TS * (1 + 1e-12), PAPER_FS_HZ)
    assert int(d) == 3 and float(a) < 1e-10
    da = jax.grad(lambda t: plant.split_delay(t, PAPER_FS_HZ)[1])(2.3 * TS)
    assert float(da) == PAPER_FS_HZ


def _coupled():
    res = gyrojax.Resonator(kxy=3e4, kyx=-2e4, dxy=0.7, dyx=-0.4)
    wx, wy = 2 * np.pi * float(res.fx_hz), 2 * np.pi * float(res.fy_hz)
    return plant.resonator_matrices(res), _scale([wx, wy]), np.diag([wx**2, wy**2]) / TS


def _exact_at_rate(A0, Ar, B, omega, alpha):
    return plant.discretize(A0 + omega * Ar, B, TS, alpha)


@pytest.mark.parametrize("alpha", [0.0, 0.3])
def test_rate_expansion_error_is_second_order(alpha):
    # A_d(O) - [A_d + O dA_d] = O^2/2 d2A_d: doubling O must quadruple the error. Rates
    # from 20 to 160 rad/s keep the error (~(O Ts)^2 ~ 1e-8..1e-6 relative) far above
    # round-off (1e-15), so the fitted log-log slope is 2 to within the O^3 term's
    # relative weight O Ts ~ 1e-3; we require 2 +- 0.02.
    (A0, Ar, B), D, Du = _coupled()
    p0, dp = plant.discretize_rate_expansion(A0, Ar, B, TS, alpha)
    omegas = np.array([20.0, 40.0, 80.0, 160.0])
    errs = []
    for om in omegas:
        ex = _exact_at_rate(A0, Ar, B, om, alpha)
        errs.append(
            max(
                _balanced_err(p0.Ad + om * dp.dAd, ex.Ad, D),
                _balanced_err(p0.gamma0 + om * dp.dgamma0, ex.gamma0, D, Du),
            )
        )
    slope = np.polyfit(np.log(omegas), np.log(errs), 1)[0]
    assert abs(slope - 2.0) < 0.02, (slope, errs)
    # And its size: (O Ts)^2 times an O(1) factor at the paper's largest rate (200 deg/s).
    om = np.deg2rad(200.0)
    ex = _exact_at_rate(A0, Ar, B, om, alpha)
    assert _balanced_err(p0.Ad + om * dp.dAd, ex.Ad, D) < 10 * (om * TS) ** 2


@pytest.mark.parametrize("alpha", [0.0, 0.3, 0.999])
def test_rate_derivative_matches_scipy_frechet_and_finite_difference(alpha):
    # Oracle 1: scipy.linalg.expm_frechet of the Van Loan matrix (independent code), run
    # on the matrix balanced by this test's own scaling S = diag(1, wx, 1, wy, wx, wy):
    # unbalanced, scipy's Frechet derivative itself loses ~10 digits here (measured
    # 4e-10). Both are then backward stable: agreement 1e-12 normwise, balanced.
    (A0, Ar, B), D, Du = _coupled()
    p0, dp = plant.discretize_rate_expansion(A0, Ar, B, TS, alpha)
    A0n, Arn, Bn = (np.asarray(m) for m in (A0, Ar, B))
    s = np.concatenate([np.diag(D), np.diag(D)[1::2]])

    def vl_frechet(t):
        M = np.zeros((6, 6))
        E = np.zeros((6, 6))
        M[:4, :4], M[:4, 4:], E[:4, :4] = A0n * t, Bn * t, Arn * t
        X, L = scipy.linalg.expm_frechet(M * s / s[:, None], E * s / s[:, None])
        X, L = X * s[:, None] / s, L * s[:, None] / s
        return X[:4, :4], X[:4, 4:], L[:4, :4], L[:4, 4:]

    P0, _, dP0, dG0 = vl_frechet((1 - alpha) * TS)
    P1, G1, dP1, dG1 = vl_frechet(alpha * TS)
    assert _balanced_err(dp.dAd, dP0 @ P1 + P0 @ dP1, D) < 1e-12
    assert _balanced_err(dp.dgamma0, dG0, D, Du) < 1e-12
    if alpha > 0:
        assert _balanced_err(dp.dgamma1, dP0 @ G1 + P0 @ dG1, D, Du) < 1e-12
    # Oracle 2: central differences of the exact discretisation in O. A_d depends on O
    # through O Ts, so truncation is ~ (h Ts)^2 / 6 relative and round-off
    # eps |A_d| / (h |dA_d|) ~ eps / (h Ts); h = eps^(1/3) / Ts ~ 1.2 rad/s balances them
    # at ~ eps^(2/3) ~ 4e-11 relative (measured 4.7e-11 at h = 1). Tolerance 1e-9 (25x).
    h = EPS ** (1 / 3) / TS
    fd = (
        np.asarray(_exact_at_rate(A0, Ar, B, h, alpha).Ad)
        - np.asarray(_exact_at_rate(A0, Ar, B, -h, alpha).Ad)
    ) / (2 * h)
    assert _balanced_err(dp.dAd, fd, D) < 1e-9
    # Oracle 3: jax forward-mode through the (balanced) expm agrees with the Frechet form.
    jvp = jax.jvp(lambda o: _exact_at_rate(A0, Ar, B, o, alpha).Ad, (0.0,), (1.0,))[1]
    assert _balanced_err(dp.dAd, jvp, D) < 1e-12


def _expm_extended(A):
    """$e^A$ in x87 extended precision (eps 1.1e-19): degree-30 Taylor of $A/2^k$ with
    $\\|A/2^k\\|_1 \\le 0.1$ (truncation $0.1^{31}/31! \\approx 10^{-65}$), then $k$
    squarings, each at most doubling the relative error: $2^k \\cdot 1.1\\times10^{-19}$, under
    $10^{-16}$ for the norms below ($k \\le 9$)."""
    A = np.asarray(A, np.longdouble)
    norm = float(np.max(np.sum(np.abs(A), axis=0)))
    k = max(0, int(np.ceil(np.log2(max(norm, 1e-300) / 0.1))))
    X = A / np.longdouble(2) ** k
    R = np.eye(len(A), dtype=np.longdouble)
    term = R.copy()
    for j in range(1, 31):
        term = term @ X / j
        R = R + term
    for _ in range(k):
        R = R @ R
    return R


@pytest.mark.parametrize("norm", [1e-3, 0.3, 3.0, 10.0, 40.0])
def test_expm_and_frechet_match_an_extended_precision_reference(norm):
    # `plant._expm` is scaling and squaring of a Taylor series (s = 0..6 over these norms).
    # Oracle: `_expm_extended`, and for the Frechet derivative the same of the block
    # matrix [[A, E], [0, A]], whose upper-right block is L(A, E) exactly. A backward
    # stable exponential has normwise forward error ~ kappa_exp(A) u, kappa_exp ~ 1 + |A|
    # for these matrices (Higham 2008, Sec. 10.2); the measured worst over 8 draws is
    # 2.1 (1 + |A|_1) eps (e^A alone 0.9; scipy's expm 32), so 10 (1 + |A|_1) eps allows
    # the constant.
    rng = np.random.default_rng(int(norm * 1000))
    A = rng.standard_normal((8, 6, 6))
    A *= norm / np.max(np.sum(np.abs(A), axis=1), axis=1)[:, None, None]
    E = rng.standard_normal((8, 6, 6))
    got = np.asarray(plant._expm(jnp.asarray(A)))
    got2, L = (np.asarray(x) for x in plant._expm_frechet(jnp.asarray(A), jnp.asarray(E)))
    tol = 10 * (1 + norm) * EPS
    for a, e, g, g2, lg in zip(A, E, got, got2, L, strict=True):
        ref = _expm_extended(a).astype(float)
        assert np.linalg.norm(g - ref, 1) / np.linalg.norm(ref, 1) < tol
        assert np.linalg.norm(g2 - ref, 1) / np.linalg.norm(ref, 1) < tol
        big = np.block([[a, e], [np.zeros_like(a), a]])
        lref = _expm_extended(big)[:6, 6:].astype(float)
        assert np.linalg.norm(lg - lref, 1) / np.linalg.norm(lref, 1) < tol


def test_expm_beyond_its_squarings_is_nan_not_wrong():
    # 1-norm 3 * 2^32: s = 34 squarings, more than `MAX_SQUARINGS` allows.
    big = jnp.diag(jnp.array([-1.0, -2.0, -3.0])) * 2.0**32
    assert np.all(np.isnan(np.asarray(plant._expm(big))))
    # Within them it squares (s = 6 here): e^x of a diagonal, whose relative error is
    # ~|x| eps = 8e-15 at |x| = 38; 1e-13 allows 12x that.
    ok = jnp.diag(jnp.array([-1.0, 0.5])) * 38.0
    x = np.diag(np.asarray(ok))
    np.testing.assert_allclose(np.diag(np.asarray(plant._expm(ok))), np.exp(x), rtol=1e-13)


def test_second_derivative_of_the_exponential_matches_extended_precision():
    # The fit's tangent lanes take jvp of `_expm_frechet` (the rate expansion's Frechet
    # derivative, differentiated in theta): d/de L(A + e D, E). Oracle: the same identity
    # one level up in extended precision, the upper-right n x n of the (0, 1) block of
    # exp([[Z, dZ], [0, Z]]), Z = [[A, E], [0, A]], dZ = diag(D, D). Norms ~1, so the
    # tolerance of the test above at |A|_1 = 1 (20 eps) holds; 100 eps for the two nested
    # block exponentials' constants.
    rng = np.random.default_rng(7)
    A, E, D = (rng.standard_normal((6, 6)) / 6 for _ in range(3))
    _, (dX, dL) = jax.jvp(
        lambda a: plant._expm_frechet(a, jnp.asarray(E)), (jnp.asarray(A),), (jnp.asarray(D),)
    )
    z = np.zeros((6, 6))
    Z = np.block([[A, E], [z, A]])
    dZ = np.block([[D, z], [z, D]])
    big = _expm_extended(np.block([[Z, dZ], [np.zeros_like(Z), Z]])).astype(float)
    ref_dX, ref_dL = big[:6, 12:18], big[:6, 18:]
    for got, ref in ((dX, ref_dX), (dL, ref_dL)):
        assert np.linalg.norm(np.asarray(got) - ref, 1) / np.linalg.norm(ref, 1) < 100 * EPS
