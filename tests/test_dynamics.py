"""Dynamics models and the one-step integrators of TimeGrid.

Independent truths: central finite differences, a hand-written numpy transcription of the paper's quadrotor
equations (paper §V-B2), the analytic solution of linear ODEs, and Simpson's rule exactness for cubics.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfcx import CustomDynamics, DoubleIntegrator, Quadrotor, TimeGrid

FD_EPS = 1e-6


def _fd_jacobian(fun, x, eps=FD_EPS):
    """Central finite-difference Jacobian of a numpy-returning fun at x (columns = inputs)."""
    x = np.asarray(x, dtype=np.float64)
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = eps
        cols.append((np.asarray(fun(x + e)) - np.asarray(fun(x - e))) / (2 * eps))
    return np.stack(cols, axis=-1)


def _custom_fn(t, z, u):
    # A nonlinear, time-dependent 4-state / 2-control model.
    return jnp.stack(
        [
            z[2],
            z[3],
            jnp.sin(z[0]) * u[0] + t * z[1] ** 2,
            jnp.cos(z[1] * u[1]) - 0.3 * z[3] + jnp.exp(-t) * u[0] * z[0],
        ]
    )


def _models():
    return [
        ("double-integrator", DoubleIntegrator()),
        ("quadrotor", Quadrotor()),
        ("quadrotor-m2-g3", Quadrotor(mass=2.0, gravity=3.7)),
        ("custom", CustomDynamics(fn=_custom_fn, d=4, q=2, position_dim=2)),
    ]


@pytest.mark.parametrize("name,model", _models(), ids=[m[0] for m in _models()])
@pytest.mark.parametrize("seed", [0, 1])
def test_jacobians_match_finite_differences(name, model, seed):
    rng = np.random.default_rng(seed)
    d, q = model.state_dim, model.control_dim
    t = 0.37
    z = rng.normal(size=d)
    u = rng.normal(size=q) + (9.0 if name.startswith("quadrotor") else 0.0) * np.eye(q)[0]
    jz, ju = jax.jacobian(model, argnums=(1, 2))(jnp.asarray(t), jnp.asarray(z), jnp.asarray(u))
    assert jz.shape == (d, d) and ju.shape == (d, q)
    fd_z = _fd_jacobian(lambda zz: model(jnp.asarray(t), jnp.asarray(zz), jnp.asarray(u)), z)
    fd_u = _fd_jacobian(lambda uu: model(jnp.asarray(t), jnp.asarray(z), jnp.asarray(uu)), u)
    # central differences with eps=1e-6 in float64: truncation ~eps^2*|f'''| + rounding ~1e-16*|f|/eps
    np.testing.assert_allclose(np.asarray(jz), fd_z, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(ju), fd_u, rtol=1e-6, atol=1e-7)


def test_double_integrator_formula():
    rng = np.random.default_rng(3)
    z, u = rng.normal(size=6), rng.normal(size=3)
    out = np.asarray(DoubleIntegrator()(0.0, jnp.asarray(z), jnp.asarray(u)))
    np.testing.assert_array_equal(out, np.concatenate([z[3:], u]))
    assert DoubleIntegrator().state_dim == 6 and DoubleIntegrator().control_dim == 3
    np.testing.assert_array_equal(np.asarray(DoubleIntegrator().position(jnp.asarray(z))), z[:3])


def _quadrotor_numpy(z, u, m, g):
    """The paper's quadrotor equations (§V-B2), transcribed line by line."""
    _x, _y, _z, psi, theta, phi, vx, vy, vz, vpsi, vtheta, vphi = z
    uu, tpsi, ttheta, tphi = u
    return np.array(
        [
            vx,
            vy,
            vz,
            vpsi,
            vtheta,
            vphi,
            uu / m * (np.sin(phi) * np.sin(psi) + np.cos(phi) * np.cos(psi) * np.sin(theta)),
            uu / m * (-np.cos(psi) * np.sin(phi) + np.cos(phi) * np.sin(theta) * np.sin(psi)),
            uu / m * np.cos(theta) * np.cos(phi) - g,
            tpsi,
            ttheta,
            tphi,
        ]
    )


@pytest.mark.parametrize("m,g", [(1.0, 9.81), (2.5, 3.7), (0.4, 0.0)])
def test_quadrotor_matches_paper_equations(m, g):
    rng = np.random.default_rng(7)
    model = Quadrotor(mass=m, gravity=g)
    assert model.state_dim == 12 and model.control_dim == 4
    for _ in range(5):
        z = rng.uniform(-np.pi, np.pi, size=12)
        u = rng.normal(size=4) * 5.0
        got = np.asarray(model(jnp.asarray(0.1), jnp.asarray(z), jnp.asarray(u)))
        np.testing.assert_allclose(got, _quadrotor_numpy(z, u, m, g), rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("m,g", [(1.0, 9.81), (2.0, 9.81), (0.7, 1.62)])
def test_quadrotor_hover(m, g):
    model = Quadrotor(mass=m, gravity=g)
    z = jnp.zeros(12).at[:3].set(jnp.array([1.0, -2.0, 3.0]))
    u = jnp.array([m * g, 0.0, 0.0, 0.0])
    out = np.asarray(model(0.0, z, u))
    np.testing.assert_allclose(out, np.zeros(12), atol=1e-14)
    # Zero thrust: free fall with acceleration -g.
    out0 = np.asarray(model(0.0, z, jnp.zeros(4)))
    assert out0[8] == pytest.approx(-g, abs=1e-14)
    # Double the hover thrust: net upward acceleration +g.
    out2 = np.asarray(model(0.0, z, u.at[0].set(2 * m * g)))
    assert out2[8] == pytest.approx(g, rel=1e-13, abs=1e-14)


def test_custom_dynamics_wraps_fn():
    model = CustomDynamics(fn=_custom_fn, d=4, q=2, position_dim=2)
    rng = np.random.default_rng(4)
    z, u = rng.normal(size=4), rng.normal(size=2)
    t = 0.8
    expected = np.array(
        [
            z[2],
            z[3],
            np.sin(z[0]) * u[0] + t * z[1] ** 2,
            np.cos(z[1] * u[1]) - 0.3 * z[3] + np.exp(-t) * u[0] * z[0],
        ]
    )
    np.testing.assert_allclose(np.asarray(model(jnp.asarray(t), jnp.asarray(z), jnp.asarray(u))), expected, rtol=1e-13)
    assert model.state_dim == 4 and model.control_dim == 2
    np.testing.assert_array_equal(np.asarray(model.position(jnp.asarray(z))), z[:2])
    # vmaps over agents
    zs = rng.normal(size=(5, 4))
    us = rng.normal(size=(5, 2))
    batched = jax.vmap(model, in_axes=(None, 0, 0))(jnp.asarray(t), jnp.asarray(zs), jnp.asarray(us))
    for i in range(5):
        np.testing.assert_allclose(
            np.asarray(batched[i]), np.asarray(model(t, jnp.asarray(zs[i]), jnp.asarray(us[i]))), rtol=1e-14
        )


# ---------------------------------------------------------------- TimeGrid


def _integrate(grid: TimeGrid, f, z0, u):
    z = jnp.asarray(z0)
    for k in range(grid.n):
        z = grid.step(f, jnp.asarray(k * grid.h), z, u)
    return np.asarray(z)


def test_grid_basics():
    g = TimeGrid(T=2.0, n=8)
    assert g.h == pytest.approx(0.25)
    np.testing.assert_allclose(np.asarray(g.times()), np.linspace(0.0, 2.0, 9), atol=1e-15)
    assert TimeGrid().scheme == "euler" and TimeGrid().n == 50 and TimeGrid().T == 1.0


def _linear_rhs():
    # dz/dt = A z + b u, u constant: exact z(T) = e^{AT} z0 + A^{-1}(e^{AT} - I) b u.
    A = np.array([[-1.0, 2.0], [-2.0, -0.5]])
    b = np.array([[0.3], [1.0]])
    return A, b


def _linear_exact(T, z0, u):
    from scipy.linalg import expm

    A, b = _linear_rhs()
    E = expm(A * T)
    return E @ z0 + np.linalg.solve(A, (E - np.eye(2)) @ (b @ u))


@pytest.mark.parametrize(
    "scheme,ns,order",
    [("euler", (20, 40, 80), 1.0), ("rk4", (8, 16, 32), 4.0)],
)
@pytest.mark.parametrize("system", ["decay", "linear"])
def test_global_order(scheme, ns, order, system):
    T = 1.5
    if system == "decay":
        f = lambda t, z, u: -z  # noqa: E731
        z0 = np.array([1.0, -2.0])
        u = jnp.zeros(1)
        exact = z0 * np.exp(-T)
    else:
        A, b = _linear_rhs()
        Aj, bj = jnp.asarray(A), jnp.asarray(b)
        f = lambda t, z, u: Aj @ z + bj @ u  # noqa: E731
        z0 = np.array([1.0, 0.5])
        u = jnp.array([0.7])
        exact = _linear_exact(T, z0, np.array([0.7]))
    hs, errs = [], []
    for n in ns:
        grid = TimeGrid(T=T, n=n, scheme=scheme)
        errs.append(np.linalg.norm(_integrate(grid, f, z0, u) - exact))
        hs.append(grid.h)
    slope = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    assert abs(slope - order) < 0.2, (slope, errs)


def test_rk4_time_argument_at_midpoints():
    # dz/dt = t^3 (and t^2): RK4 with u held constant reduces to Simpson's rule, exact for cubics,
    # so this only passes when f receives t_k, t_k + h/2 and t_k + h.
    f = lambda t, z, u: jnp.stack([t**3, t**2 * u[0]])  # noqa: E731
    grid = TimeGrid(T=1.3, n=3, scheme="rk4")
    out = _integrate(grid, f, np.zeros(2), jnp.array([2.0]))
    np.testing.assert_allclose(out, [1.3**4 / 4, 2.0 * 1.3**3 / 3], rtol=1e-13)
    # Euler is the left Riemann sum.
    grid_e = TimeGrid(T=1.0, n=4, scheme="euler")
    out_e = _integrate(grid_e, f, np.zeros(2), jnp.array([1.0]))
    ts = np.arange(4) * 0.25
    np.testing.assert_allclose(out_e, [0.25 * np.sum(ts**3), 0.25 * np.sum(ts**2)], rtol=1e-13)


def test_euler_step_formula():
    model = Quadrotor()
    rng = np.random.default_rng(11)
    z, u = rng.normal(size=12), rng.normal(size=4)
    grid = TimeGrid(T=1.0, n=50)
    got = np.asarray(grid.step(model, jnp.asarray(0.0), jnp.asarray(z), jnp.asarray(u)))
    np.testing.assert_allclose(got, z + 0.02 * _quadrotor_numpy(z, u, 1.0, 9.81), rtol=1e-13, atol=1e-14)
