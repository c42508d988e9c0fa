import jax
import jax.numpy as jnp
import numpy as np
import pytest

import scvjax
from scvjax.model.plant import PlantParams, cavity_geometry, plant_matrices, planing_force


def closed_forms(cx0=0.82, fin_arm=0.75):
    """Independent numpy transcription of the notes' closed forms."""
    V, sigma, Rn, R, L, n, k, rho = 75.0, 0.03, 0.0191, 0.0508, 1.8, 0.5, 2.0, 1000.0
    a = 7 / 9
    b = 17 / 36 * L
    S = 11 / 60 * R**2 + 133 / 405 * L**2
    C = 0.5 * cx0 * (1 + sigma) * (Rn / R) ** 2
    den = k * (a * S - b * b)
    K = n * C * V / den
    if fin_arm == 0.75:  # eq. (13) as printed
        a33 = K * (0.75 * b - S / L)
        a34 = n * C * V / (4 * den) * (9 / 4 * b * L - 3 * S) + V
        a43 = K * (b / L - 0.75 * a)
        a44 = n * C * V / (4 * den) * (3 * b - 9 / 4 * a * L)
    else:  # eqs. (6)-(7): fin at l_f = L
        a33 = K * (b - S / L)
        a34 = K * (b * L - S) + V
        a43 = K * (b / L - a)
        a44 = K * (b - a * L)
    ms = rho * np.pi * R**2 * L
    return dict(a33=a33, a34=a34, a43=a43, a44=a44, b31=V * a33, b41=V * a43,
                b32=S * C * V**2 / (den * L), b42=-b * C * V**2 / (den * L),
                d3=(S - b * L) / (den * ms), d4=(a * L - b) / (den * ms))


def entries(m):
    A, B, Dp = np.asarray(m.A), np.asarray(m.B), np.asarray(m.Dp)
    return dict(a33=A[2, 2], a34=A[2, 3], a43=A[3, 2], a44=A[3, 3], b31=B[2, 0], b32=B[2, 1],
                b41=B[3, 0], b42=B[3, 1], d3=Dp[2], d4=Dp[3])


@pytest.mark.parametrize("cx0", [0.82, 0.738, 0.902])
@pytest.mark.parametrize("fin_arm", [0.75, 1.0])
def test_coefficients_equal_closed_forms(cx0, fin_arm):
    got = entries(plant_matrices(PlantParams(cx0=cx0, fin_arm=fin_arm)))
    want = closed_forms(cx0, fin_arm)
    for key in want:
        assert got[key] == pytest.approx(want[key], rel=1e-9, abs=1e-12), key


def test_nominal_numbers_from_notes():
    m = plant_matrices(PlantParams())
    got = entries(m)
    notes = dict(a33=0.489745, a34=75.661156, a43=-1.179727, a44=-1.592632, b31=36.730901, b32=941.840882,
                 b41=-88.479537, b42=-752.076062, d3=-0.151296, d4=0.178750)
    for key, val in notes.items():
        assert got[key] == pytest.approx(val, abs=2e-6), key
    A = np.asarray(m.A)
    assert A[0, 1] == -75.0 and A[0, 2] == 1.0 and A[1, 3] == 1.0
    np.testing.assert_array_equal(np.asarray(m.Cg), [0, 0, 9.81, 0])
    eig = np.sort_complex(np.linalg.eigvals(A))
    np.testing.assert_allclose(eig.real, [-0.5514, -0.5514, 0, 0], atol=1e-4)
    np.testing.assert_allclose(np.sort(np.abs(eig.imag)), [0, 0, 9.3902, 9.3902], atol=1e-4)


def test_cavity_numbers_from_notes():
    c = cavity_geometry(PlantParams())
    assert float(c.Rc) == pytest.approx(0.0901755, abs=1e-7)
    assert float(c.Rc_dot) == pytest.approx(-3.29655, abs=1e-5)
    assert float(c.R_prime) == pytest.approx(0.775108, abs=1e-6)
    assert float(c.w_threshold) == pytest.approx(1.64064, abs=1e-5)


def test_cx0_changes_everything_that_depends_on_it():
    lo, hi = PlantParams(cx0=0.738), PlantParams(cx0=0.902)
    assert not np.allclose(plant_matrices(lo).B, plant_matrices(hi).B)
    assert float(cavity_geometry(lo).Rc) < float(cavity_geometry(hi).Rc)
    assert float(cavity_geometry(lo).Rc_dot) != float(cavity_geometry(hi).Rc_dot)
    assert float(planing_force(3.0, lo)) != float(planing_force(3.0, hi))


def test_planing_force_samples_and_shape():
    assert float(planing_force(2.0)) == pytest.approx(-919.85, abs=0.01)
    assert float(planing_force(3.0)) == pytest.approx(-1929.13, abs=0.01)
    thr = float(cavity_geometry(PlantParams()).w_threshold)
    w_in = np.linspace(-thr, thr, 101)
    np.testing.assert_array_equal(np.asarray(jax.vmap(planing_force)(jnp.asarray(w_in))), 0.0)
    # continuity at the threshold, from outside
    for eps in (1e-4, 1e-6, 1e-8):
        assert abs(float(planing_force(thr + eps))) < 1e4 * eps
        assert abs(float(planing_force(-thr - eps))) < 1e4 * eps
    # odd in w
    w = jnp.linspace(-6.0, 6.0, 241)
    Fp = jax.vmap(planing_force)(w)
    np.testing.assert_allclose(np.asarray(Fp), -np.asarray(Fp[::-1]), rtol=1e-12, atol=1e-9)
    # monotone growth of |F_p| once immersed
    out = np.asarray(Fp)[np.asarray(w) > thr]
    assert np.all(np.diff(np.abs(out)) > 0)


def test_dynamics_matches_matrices():
    p = PlantParams()
    x = jnp.array([1.0, 0.01, 2.5, -0.3])
    u = jnp.array([0.02, -0.01])
    m = plant_matrices(p)
    want = m.A @ x + m.B @ u + m.Cg + m.Dp * planing_force(x[2], p)
    np.testing.assert_allclose(np.asarray(scvjax.dynamics(0.0, x, u, p)), np.asarray(want), rtol=1e-14)
    # jit / vmap / grad compatible
    f = jax.jit(scvjax.dynamics)
    xs = jnp.stack([x, 2 * x])
    ys = jax.vmap(lambda xx: f(0.0, xx, u, p))(xs)
    assert ys.shape == (2, 4)
    gcx = jax.grad(lambda c: scvjax.dynamics(0.0, x, u, p._replace(cx0=c))[2])(0.82)
    h = 1e-6
    fd = (scvjax.dynamics(0.0, x, u, p._replace(cx0=0.82 + h))[2]
          - scvjax.dynamics(0.0, x, u, p._replace(cx0=0.82 - h))[2]) / (2 * h)
    assert float(gcx) == pytest.approx(float(fd), rel=1e-6)
