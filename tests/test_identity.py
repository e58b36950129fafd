"""The problem fingerprint sees every array, constant and callable a problem computes with (issue 13, item 2).

The truth: two problems that compute different things must have different fingerprints, the same problem built
twice the same one; a problem whose identity cannot be established is refused for reuse and resume, in one line.
"""

import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mfcx
from mfcx._identity import describe_unknown, digest


def _problem(
    *,
    S=np.eye(3),
    dyn_gain=1.0,
    kernel_scale=1.0,
    cost_weight=1.0,
    terminal_weight=1.0,
    features=None,
    dynamics=None,
) -> mfcx.Problem:
    S = jnp.asarray(S)
    feats = features or mfcx.CustomFeatures(fn=lambda x: S @ x, n_features=3)

    def f(t, z, u):
        return jnp.concatenate([z[3:], dyn_gain * u])

    return mfcx.Problem(
        dynamics=dynamics or mfcx.CustomDynamics(fn=f, d=6, q=3),
        kernel=mfcx.CustomKernel(fn=lambda x, y: kernel_scale * jnp.exp(-jnp.sum((x - y) ** 2))),
        expansion=mfcx.KernelExpansion(feats),
        terminal_cost=mfcx.CustomTerminalCost(lambda z: terminal_weight * jnp.sum(z**2)),
        running_cost=mfcx.CustomRunningCost(lambda t, z, u: cost_weight * jnp.sum(u**2)),
        state_cost=mfcx.CustomStateCost(lambda t, z: cost_weight * 0.0 * jnp.sum(z)),
        initial=mfcx.GaussianInitial(np.zeros(6), 0.5),
        grid=mfcx.TimeGrid(T=1.0, n=4),
    )


def test_the_same_problem_built_twice_has_the_same_fingerprint():
    assert _problem().fingerprint() == _problem().fingerprint()
    assert _problem().identity_gaps() == []
    for name in mfcx.PRESETS:
        a, b = (mfcx.build_problem(mfcx.preset(name)) for _ in range(2))
        assert a.identity_gaps() == [] and a.fingerprint() == b.fingerprint()


@pytest.mark.parametrize(
    "change",
    [
        {"S": 5 * np.eye(3)},  # the case: a custom feature map closing over S = I or S = 5 I
        {"S": np.diag([1.0, 1.0, 1.0 + 1e-12])},  # one entry, in its last bits
        {"dyn_gain": 2.0},  # a number the dynamics close over
        {"kernel_scale": 0.5},  # ... the kernel
        {"cost_weight": 3.0},  # ... the running and state costs
        {"terminal_weight": 3.0},  # ... the terminal cost
    ],
    ids=["features-S", "features-S-last-bits", "dynamics", "kernel", "running-cost", "terminal-cost"],
)
def test_a_changed_closure_changes_the_fingerprint(change):
    assert _problem(**change).fingerprint() != _problem().fingerprint()


GAIN = np.array([1.0, 2.0, 3.0])


def _reads_a_global(x):
    return GAIN * x


def test_module_globals_defaults_partials_and_methods_are_seen():
    global GAIN
    before = digest(mfcx.CustomFeatures(fn=_reads_a_global, n_features=3))
    GAIN = np.array([1.0, 2.0, 4.0])
    try:
        after = digest(mfcx.CustomFeatures(fn=_reads_a_global, n_features=3))
    finally:
        GAIN = np.array([1.0, 2.0, 3.0])
    assert before is not None and after is not None and before != after
    # default arguments
    assert digest(lambda x, s=1.0: s * x) != digest(lambda x, s=2.0: s * x)
    # functools.partial
    import functools

    def scaled(x, s):
        return s * x

    assert digest(functools.partial(scaled, s=1.0)) != digest(functools.partial(scaled, s=2.0))

    # a callable object and a bound method see their instance's arrays
    class Map:
        def __init__(self, w):
            self.w = w

        def __call__(self, x):
            return self.w * x

    assert digest(Map(np.ones(3))) != digest(Map(2 * np.ones(3)))
    assert digest(Map(np.ones(3)).__call__) != digest(Map(2 * np.ones(3)).__call__)
    # library functions by name; precision does not matter (values do)
    assert digest(jnp.tanh) != digest(jnp.sin)
    assert digest(np.ones(3, np.float32)) == digest(np.ones(3, np.float64))


def test_equinox_models_are_seen_through_their_fields():
    base = mfcx.build_problem(mfcx.preset("quadrotor"))
    heavier = mfcx.Problem(**{**_fields(base), "dynamics": mfcx.Quadrotor(mass=1.5)})
    other_weights = mfcx.Problem(
        **{
            **_fields(base),
            "expansion": mfcx.KernelExpansion(
                jax.tree_util.tree_map(lambda w: w * 1.01, base.expansion.features),  # every weight 1 % larger
                base.expansion.K_r,
                base.expansion.centers,
            ),
        }
    )
    assert len({base.fingerprint(), heavier.fingerprint(), other_weights.fingerprint()}) == 3


def _fields(problem):
    import dataclasses

    return {f.name: getattr(problem, f.name) for f in dataclasses.fields(problem)}


LOCK = threading.Lock()


def _unhashable_features():
    return mfcx.CustomFeatures(fn=lambda x: x if LOCK else -x, n_features=3)


def test_an_unidentifiable_callable_is_said_and_named_identity_closes_the_gap():
    problem = _problem(features=_unhashable_features())
    gaps = problem.identity_gaps()
    assert len(gaps) == 1 and gaps[0].startswith("expansion.features.fn") and "'LOCK'" in gaps[0], gaps
    assert "lock" in describe_unknown(_unhashable_features())
    named = mfcx.CustomFeatures(fn=lambda x: x if LOCK else -x, n_features=3, identity="flip-v1")
    assert _problem(features=named).identity_gaps() == []
    renamed = mfcx.CustomFeatures(fn=lambda x: x if LOCK else -x, n_features=3, identity="flip-v2")
    assert _problem(features=named).fingerprint() != _problem(features=renamed).fingerprint()
    with pytest.raises(ValueError, match=r"features\.identity: expected None or a non-empty string"):
        mfcx.CustomFeatures(fn=lambda x: x, n_features=3, identity="")


def test_reuse_and_resume_refuse_a_problem_without_identity(tmp_path):
    """load_dual(path, problem) refuses another problem's a and an unidentifiable problem; so does a resume."""
    rff = mfcx.RandomFourierFeatures.sample(__import__("jax").random.PRNGKey(0), 4)
    saved = _problem(features=rff)
    a = np.zeros((saved.n, saved.r))
    mfcx.save_dual(tmp_path / "a.npz", saved, a)
    got, *_ = mfcx.load_dual(tmp_path / "a.npz", saved)
    np.testing.assert_array_equal(got, a)
    with pytest.raises(ValueError, match="a was computed for another problem") as exc:
        mfcx.load_dual(tmp_path / "a.npz", _problem(features=rff, dyn_gain=2.0))
    assert "\n" not in str(exc.value)
    blind = _problem(
        features=rff, dynamics=mfcx.CustomDynamics(fn=lambda t, z, u: -z if LOCK.locked() else z, d=6, q=3)
    )
    with pytest.raises(ValueError, match=r"cannot reuse the a of .*identity cannot be established \(dynamics.fn"):
        mfcx.load_dual(tmp_path / "a.npz", blind)
    # an a saved from an unidentifiable problem cannot be matched to any problem later
    mfcx.save_dual(tmp_path / "blind.npz", blind, a)
    with pytest.raises(ValueError, match="had no established identity"):
        mfcx.load_dual(tmp_path / "blind.npz", saved)
    # resume
    solver = mfcx.PrimalDual(primal=mfcx.LBFGS(iterations=1), max_outer=1)
    ck = mfcx.Checkpointer.for_solve(tmp_path / "ck.npz", blind, solver)
    with pytest.raises(ValueError, match="cannot resume: the problem's identity cannot be established"):
        ck.load(solver.snapshot_template(blind))
