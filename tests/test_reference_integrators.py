import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.linalg import expm

from scvjax.sim.integrators import integrate_interval
from scvjax.model.reference import paper_reference, reference_at, sine_reference, smooth_step_reference


def test_paper_reference_values():
    ref = paper_reference()
    p0 = reference_at(0.0, ref)
    np.testing.assert_allclose(np.asarray(p0.x_d), [20.0, 0.0, 2.0, 0.0])
    np.testing.assert_allclose(np.asarray(p0.u_d), [20.0, 0.0])
    np.testing.assert_allclose(np.asarray(ref.A_d), [[0, 0, 1, 0], [0, 0, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 0]])
    t = 1.3
    assert float(reference_at(t, ref).x_d[0]) == pytest.approx(2 * np.sin(t) + 20)
    assert float(reference_at(t, ref).u_d[0]) == pytest.approx(20.0)


@pytest.mark.parametrize("ref", [paper_reference(), sine_reference(5.0, 1.0, 2.0),
                                 smooth_step_reference(0.0, 20.0, 0.5, 2.0)])
def test_reference_satisfies_its_state_equation(ref):
    for t in np.linspace(0.0, 4.0, 17):
        p = reference_at(t, ref)
        np.testing.assert_allclose(np.asarray(p.xd_dot), np.asarray(ref.A_d @ p.x_d + ref.B_d @ p.u_d), atol=1e-12)
        # xd_dot is the true derivative of x_d
        fd = (reference_at(t + 1e-6, ref).x_d - reference_at(t - 1e-6, ref).x_d) / 2e-6
        np.testing.assert_allclose(np.asarray(fd), np.asarray(p.xd_dot), atol=1e-4)  # FD error at the step's ends


def test_smooth_step_endpoints():
    ref = smooth_step_reference(1.0, 21.0, 0.5, 2.0)
    assert float(reference_at(0.0, ref).x_d[0]) == pytest.approx(1.0)
    assert float(reference_at(1.5, ref).x_d[0]) == pytest.approx(11.0)
    assert float(reference_at(3.0, ref).x_d[0]) == pytest.approx(21.0)
    assert float(reference_at(3.0, ref).u_d[0]) == pytest.approx(0.0)
    with pytest.raises(ValueError, match="duration"):
        smooth_step_reference(0.0, 1.0, 0.0, 0.0)


def _linear_error(method, h, n):
    A = jnp.array([[0.0, 1.0], [-4.0, -0.3]])
    f = lambda t, x: A @ x
    x0 = jnp.array([1.0, 0.0])
    T = 1.0
    x = x0
    for i in range(n):
        x = integrate_interval(f, i * h, x, h, method=method)
    return float(jnp.linalg.norm(x - expm(A * T) @ x0))


@pytest.mark.parametrize("method,order", [("rk4", 4), ("euler", 1)])
def test_integrator_order(method, order):
    errs = [_linear_error(method, 1.0 / n, n) for n in (20, 40, 80)]
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(np.abs(rates - order) < 0.15), rates


def test_substeps_equal_smaller_steps():
    A = jnp.array([[0.0, 1.0], [-4.0, -0.3]])
    f = lambda t, x: A @ x + jnp.array([0.0, jnp.sin(t)])
    x0 = jnp.array([1.0, 0.5])
    a = integrate_interval(f, 0.0, x0, 0.1, substeps=4)
    b = x0
    for i in range(4):
        b = integrate_interval(f, 0.025 * i, b, 0.025)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-14)
