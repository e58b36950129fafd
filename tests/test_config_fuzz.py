"""Generated configs and argument lists thrown at the CLI's validation layer, in this process.

INVALID ones (one defect each) must end with exit status 2 and ONE line that names the injected field (the dotted
key, or the argument, or the file) and says what was expected; nothing is written and JAX is never configured.
What each message must say is worked out here from the documented ranges (the tables below, `mfcx presets --keys`),
not taken from the validator.

VALID ones (every field drawn inside its documented range, the cross-field rules holding) must be ACCEPTED: the
command line gets as far as configuring JAX (stopped there: nothing is solved), with the config it resolved holding
exactly the values drawn, and that config must round-trip through its TOML form.

Hypothesis runs seeded (MFCX_FUZZ_SEED, printed) without a database; a failure prints its example and blob.
A couple of refusals run as real subprocesses at the end (exit status, one line, no traceback).
"""

from __future__ import annotations

import math
import os
import tempfile
from collections import Counter
from dataclasses import fields, is_dataclass, replace
from pathlib import Path
from unittest import mock

import jax
import pytest
import tomli_w
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from helpers import JaxReached, assert_one_line_refusal, cli_in_process, mfcx
from mfcx import cli
from mfcx._config import NAME_PATTERN, OUTERS, PRIMALS, SECTIONS, RunConfig, apply_overrides, from_dict, load_toml
from mfcx._presets import PRESETS, build_solver

SEED = int(os.environ.get("MFCX_FUZZ_SEED", "20250613"))
SETTINGS = {
    "deadline": None,
    "database": None,
    "print_blob": True,
    "suppress_health_check": [HealthCheck.too_slow, HealthCheck.filter_too_much],
}
N_TOML, N_SET, N_ARGS, N_REUSE, N_PER_FIELD = 250, 150, 80, 40, 8  # invalid cases (N_PER_FIELD for each field)
N_VALID_TOML, N_VALID_SET = 120, 120  # valid cases


@pytest.fixture(autouse=True)
def _log_seed():
    print(f"hypothesis seed {SEED} (rerun with MFCX_FUZZ_SEED={SEED})")


# ---------------------------------------------------------------- the schema, as documented

# the tables inside a section (a primal solver's or an outer loop's settings, named by solver.primal / solver.outer)
TABLES = (
    "solver.lbfgs",
    "solver.zoom_lbfgs",
    "solver.ilqr",
    "solver.switch",
    "solver.fallback",
    "solver.anderson",
    "solver.jacobi",
    "solver.proximal",
    "solver.newton",
)
L_BFGS_TABLES = ("solver.lbfgs", "solver.zoom_lbfgs")  # at least one primal iteration in each
ILQR = "solver.ilqr"  # iterations >= 1; mu_max >= mu_min
ANDERSON = "solver.anderson"  # memory 1 to 100; restart >= 1 (1 itself allowed)
JACOBI = "solver.jacobi"  # shrink in (0, 1]; grow, restart >= 1 (1 itself allowed)
FALLBACK = "solver.fallback"  # first, then: a loop other than fallback; patience 1 to 10^6; progress in (0, 1]
NEWTON = "solver.newton"  # damping, min_damping in (0, 1]; grow >= 1; cg 1 to 1000
LOOPS = ("anderson", "jacobi", "proximal", "newton")  # the outer loops a fallback may run (not itself)
SWITCH = "solver.switch"  # first, then: a primal solver other than switch; after 0 to 10^7
PRIMAL_PARTS = ("lbfgs", "zoom_lbfgs", "ilqr")  # the primal solvers a switch may run (not itself)
POSITIVE = ["problem.mass", "problem.T", "problem.sharpness", "problem.cov", "kernel.sigma", "kernel.c"]
POSITIVE += ["features.spread", "backend.cpus_per_worker"]
POSITIVE += ["kernel.beta", "solver.tol", "solver.proximal.gamma", *(f"{t}.gd_learning_rate" for t in L_BFGS_TABLES)]
POSITIVE += [f"{ILQR}.mu_min", f"{ILQR}.mu_max", f"{ANDERSON}.gamma", f"{ANDERSON}.regularisation"]
POSITIVE += [f"{JACOBI}.weight", f"{JACOBI}.min_weight", f"{NEWTON}.gamma"]
ABOVE = {f"{ILQR}.mu_factor": 1}  # finite numbers > a bound other than 0
AT_LEAST = {f"{ANDERSON}.restart": 1, f"{JACOBI}.grow": 1, f"{JACOBI}.restart": 1, "expansion.growth": 1}  # >= a bound
AT_LEAST[f"{NEWTON}.grow"] = 1
AT_MOST = {
    f"{JACOBI}.shrink": 1,
    f"{NEWTON}.damping": 1,
    f"{NEWTON}.min_damping": 1,
    f"{FALLBACK}.progress": 1,
    f"{FALLBACK}.restart_above": 1,
    "solver.quantile": 1,
    "solver.precondition_floor": 1,
}  # finite numbers > 0 and <= a bound (the bound allowed)
NONNEGATIVE = ["problem.gravity", "problem.alpha2", "problem.alpha3", "kernel.alpha1", "solver.rtol", "expansion.tol"]
INTS = {
    "problem.n": (1, 100_000),
    "problem.agents": (1, 100_000_000),
    "problem.seed": (0, 2**31 - 1),
    "features.r": (2, 100_000),
    "features.seed": (0, 2**31 - 1),
    "expansion.refinements": (0, 100),
    "expansion.check_every": (0, 1_000_000),
    "expansion.first_check": (0, 1_000_000),
    "expansion.coupled_check_every": (0, 100_000_000),
    "expansion.max_r": (2, 100_000),
    "expansion.follow": (0, 1000),
    "solver.max_outer": (1, 10_000_000),
    "solver.stall": (0, 10_000_000),
    "solver.chunk": (1, 10_000_000),
    "solver.reuse_chunk": (1, 10_000_000),
    "backend.workers": (1, 100_000),
    **{f"{t}.memory": (1, 1000) for t in L_BFGS_TABLES},
    **{f"{t}.iterations": (0, 1_000_000) for t in L_BFGS_TABLES},
    **{f"{t}.gd_iterations": (0, 10_000_000) for t in L_BFGS_TABLES},
    "solver.zoom_lbfgs.linesearch_steps": (1, 1000),
    f"{ILQR}.iterations": (1, 1_000_000),
    f"{ILQR}.ladder": (1, 8),
    f"{ANDERSON}.memory": (1, 100),
    f"{NEWTON}.cg": (1, 1000),
    f"{FALLBACK}.patience": (1, 1_000_000),
    f"{SWITCH}.after": (0, 10_000_000),
}
DYNAMICS = ("double-integrator", "quadrotor")
CHOICES = {
    "problem.dynamics": DYNAMICS,
    "problem.scheme": ("euler", "rk4"),
    "problem.obstacles": ("none", "paper", "offset", "smooth"),
    "kernel.type": ("gaussian", "imq"),
    "features.type": ("nystrom", "neural", "rff", "hermite"),
    "solver.precision": ("float32", "float64"),
    "solver.primal": ("auto", *PRIMAL_PARTS, "switch"),
    "solver.outer": ("fallback", *LOOPS),
    "solver.stop": ("auto", "averaged", "agents"),
    "solver.finish": ("iterate", "mean_field"),
    "solver.precondition": ("auto", "none"),
    f"{JACOBI}.metric": ("auto", "features", "kernel"),
    "solver.lbfgs.search": ("backtracking", "parallel"),
    "backend.type": ("local", "ray"),
    f"{FALLBACK}.first": LOOPS,
    f"{FALLBACK}.then": LOOPS,
    f"{SWITCH}.first": PRIMAL_PARTS,
    f"{SWITCH}.then": PRIMAL_PARTS,
}
VECTORS = ("problem.x_mean", "problem.target")  # one number per state dimension
STEPS = ("solver.lbfgs.steps", f"{ILQR}.steps")  # 1 to 64 positive step lengths
BOOLS = ("features.centred", f"{FALLBACK}.restart")  # true or false (no other value read as one)
# the flat [solver] keys before each solver had its own table: refused, naming the new key
MOVED = {
    "solver.iterations": "solver.lbfgs.iterations",
    "solver.memory": "solver.lbfgs.memory",
    "solver.steps": "solver.lbfgs.steps",
    "solver.gd_iterations": "solver.lbfgs.gd_iterations",
    "solver.gd_learning_rate": "solver.lbfgs.gd_learning_rate",
    "solver.gamma": "solver.proximal.gamma",
}


def _walk(prefix: str, cls: type) -> dict[str, type]:
    """``{dotted table: its class}`` of ``cls`` and the tables inside it (found from a default instance's values)."""
    out = {prefix: cls}
    for f in fields(cls):
        value = getattr(cls(), f.name)
        if is_dataclass(value):
            out |= _walk(f"{prefix}.{f.name}", type(value))
    return out


TABLE_CLASSES = {k: v for s, cls in SECTIONS.items() for k, v in _walk(s, cls).items()}  # sections and tables
SCHEMA = {
    f"{t}.{f.name}" for t, cls in TABLE_CLASSES.items() for f in fields(cls) if f"{t}.{f.name}" not in TABLE_CLASSES
}
# file paths (strings without NUL); problem.x0_file, given initial states, comes with `solve --x0` (test_x0.py)
PATHS = tuple(k for k in ("features.file", "problem.x0_file") if k == "features.file" or k in SCHEMA)
SCHEMA_KEYS = sorted(k for k in SCHEMA if k.count(".") == 2)  # the keys of tables: section.table.key
ADDRESS = "backend.address"  # "", auto or HOST:PORT (no spaces): reached only when a Ray solve starts
OTHER = (*STEPS, *BOOLS, *PATHS, ADDRESS)
FIELD_KEYS = [*POSITIVE, *NONNEGATIVE, *ABOVE, *AT_LEAST, *AT_MOST, *INTS, *CHOICES, *VECTORS, *OTHER]
STATE_DIM = {"double-integrator": 6, "quadrotor": 12}
PRESET_LIST = ", ".join(PRESETS)


def test_the_fuzz_knows_every_config_field():
    assert sorted(FIELD_KEYS) == sorted(SCHEMA)  # a new field needs its ranges here
    assert sorted(TABLES) == sorted(set(TABLE_CLASSES) - set(SECTIONS))  # and a new table its name
    assert sorted(CHOICES["solver.primal"]) == sorted({"auto", *PRIMALS}) and sorted(CHOICES["solver.outer"]) == sorted(
        OUTERS
    )
    assert sorted(LOOPS) == sorted(set(OUTERS) - {"fallback"})  # a fallback runs any loop but itself
    assert sorted(PRIMAL_PARTS) == sorted(set(PRIMALS) - {"switch"})  # a switch runs any primal solver but itself


def _nest(key: str, value: object) -> dict:
    """``{"a": {"b": value}}`` for the dotted key ``a.b`` (a TOML table per part but the last)."""
    *tables, name = key.split(".")
    out: dict = {name: value}
    for table in reversed(tables):
        out = {table: out}
    return out


def _flatten(d: dict, prefix: str = "") -> list[tuple[str, object]]:
    """(dotted key, value) of every value of nested tables ``d`` that is not a table itself."""
    out = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        out += _flatten(v, f"{key}.") if isinstance(v, dict) else [(key, v)]
    return out


def _is_number(v: object) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float))


def expected_message(key: str, value: object, dim: int) -> str:
    """How the message for ``value`` at ``key`` must start (``dim``: the state dimension of the config)."""
    if key in POSITIVE or key in NONNEGATIVE or key in ABOVE or key in AT_LEAST:
        if not _is_number(value):
            return f"{key}: expected a number, got"
        if not math.isfinite(value):
            return f"{key}: expected a finite number, got"
        relation = ">=" if key in NONNEGATIVE or key in AT_LEAST else ">"
        return f"{key}: expected a finite number {relation} {ABOVE.get(key, AT_LEAST.get(key, 0))}, got"
    if key in AT_MOST:
        if not _is_number(value):
            return f"{key}: expected a number, got"
        if not math.isfinite(value):
            return f"{key}: expected a finite number, got"
        return f"{key}: expected a finite number > 0 and <= {AT_MOST[key]}, got"
    if key in INTS:
        if isinstance(value, bool) or not isinstance(value, int):
            return f"{key}: expected an integer, got"
        return f"{key}: expected an integer from {INTS[key][0]} to {INTS[key][1]}, got {value}"
    if key in CHOICES:
        return (
            f"{key}: expected one of {', '.join(CHOICES[key])}, got"
            if isinstance(value, str)
            else f"{key}: expected a string, got"
        )
    if key in VECTORS or key in STEPS:
        if not isinstance(value, list) or not all(_is_number(x) for x in value):
            return f"{key}: expected a list of numbers, got"
        if key in STEPS and all(math.isfinite(x) for x in value):
            return f"{key}: expected a list of 1 to 64 positive step lengths, got"
        if key not in STEPS and len(value) != dim:
            return f"{key}: expected {dim} numbers (the state dimension of problem.dynamics"
        return f"{key}: expected finite numbers, got"
    if key in BOOLS:
        return f"{key}: expected true or false, got"
    if key in PATHS:
        return f"{key}: expected {'a file path (a string)' if isinstance(value, str) else 'a string'}, got"
    if key == ADDRESS:
        return f"{key}: expected {'a Ray address such as 10.0.0.1:6379 or auto' if isinstance(value, str) else 'a string'}, got"
    raise AssertionError(f"no expectation for {key}")


def expected_name_message(value: object) -> str:
    return "name: expected 1 to 100 letters, digits or _.+-" if isinstance(value, str) else "name: expected a string"


# ---------------------------------------------------------------- invalid values, key by key

NON_FINITE = st.sampled_from([math.nan, math.inf, -math.inf])
NOT_A_NUMBER = st.one_of(
    st.text(max_size=8),
    st.booleans(),
    st.lists(st.integers(0, 3), max_size=3),
    st.dictionaries(st.just("x"), st.just(1)),
)
NOT_AN_INT = st.one_of(NOT_A_NUMBER, st.floats(allow_nan=True, allow_infinity=True))
TINY_NEG = st.floats(max_value=-1e-300, allow_nan=False, allow_infinity=False)


def _int_bad(lo: int, hi: int):
    return st.one_of(st.integers(-(2**63), lo - 1), st.integers(hi + 1, 2**63 - 1), NOT_AN_INT)


def _vector_bad():
    wrong_length = st.integers(0, 20).filter(lambda n: n not in (6, 12))
    return st.one_of(
        wrong_length.flatmap(lambda n: st.lists(st.floats(-10, 10), min_size=n, max_size=n)),
        st.integers(6, 12).flatmap(
            lambda n: st.lists(st.floats(-10, 10), min_size=n - 1, max_size=n - 1).map(lambda xs: [*xs, math.nan])
        ),
        st.lists(st.text(max_size=3), min_size=1, max_size=12),
        st.floats(allow_nan=False),
        st.text(max_size=5),
    )


def bad_value(key: str):
    """Values the schema refuses at ``key``, whatever the other fields are."""
    if key in POSITIVE:
        return st.one_of(st.floats(max_value=0.0), NON_FINITE, NOT_A_NUMBER)
    if key in NONNEGATIVE:
        return st.one_of(TINY_NEG, NON_FINITE, NOT_A_NUMBER)
    if key in ABOVE:
        bound = ABOVE[key]
        return st.one_of(st.floats(max_value=float(bound)), st.integers(max_value=bound), NON_FINITE, NOT_A_NUMBER)
    if key in AT_LEAST:  # the bound itself is allowed: everything below it
        bound = AT_LEAST[key]
        below = st.floats(max_value=float(bound), exclude_max=True)
        return st.one_of(below, st.integers(max_value=bound - 1), NON_FINITE, NOT_A_NUMBER)
    if key in AT_MOST:  # > 0 and <= the bound: 0 and below, and above the bound
        bound = AT_MOST[key]
        return st.one_of(
            st.floats(max_value=0.0),
            st.floats(min_value=float(bound), exclude_min=True),
            st.integers(-(2**63), 0),
            st.integers(bound + 1, 2**63 - 1),
            st.sampled_from([math.nextafter(float(bound), math.inf), -5e-324]),
            NON_FINITE,
            NOT_A_NUMBER,
        )
    if key in INTS:
        return _int_bad(*INTS[key])
    if key in CHOICES:  # and outer-loop names: "fallback" (a fallback may not run itself), "reuse" (not by config)
        near = sorted({*CHOICES["solver.outer"], "reuse"} - set(CHOICES[key])) if key.startswith("solver.") else []
        return st.one_of(
            st.text(max_size=12).filter(lambda s: s not in CHOICES[key]),
            st.integers(),
            *([st.sampled_from(near)] if near else []),
        )
    if key in VECTORS:
        return _vector_bad()
    if key in STEPS:
        return st.one_of(
            st.just([]),
            st.lists(st.floats(0.01, 1), min_size=0, max_size=4).map(lambda xs: [*xs, -0.5]),
            st.lists(st.floats(0.01, 1), min_size=65, max_size=70),
            st.just([1.0, math.nan]),
            st.floats(0.1, 1),
        )
    if key in BOOLS:
        return st.one_of(st.integers(), st.text(max_size=4), st.floats(), st.sampled_from(["true", "false", 0, 1]))
    if key == ADDRESS:  # not a string, or one with a space or a NUL in it
        return st.one_of(
            st.integers(),
            st.lists(st.text(max_size=2), max_size=2),
            st.tuples(st.text(max_size=4), st.sampled_from([" ", "\t", "\n", "\0"]), st.text(max_size=4)).map("".join),
        )
    assert key in PATHS
    return st.one_of(
        st.integers(), st.lists(st.text(max_size=2), max_size=2), st.text(max_size=5).map(lambda s: s + "\0")
    )


def _bad_field():
    """(dotted key, value): one field with a value its schema refuses."""
    return st.sampled_from(FIELD_KEYS).flatmap(lambda k: st.tuples(st.just(k), bad_value(k)))


def _unknown_key():
    """(section or table, key, value, expected message) of a key no section or table has (and that never was one)."""
    section = st.sampled_from(list(TABLE_CLASSES))
    return section.flatmap(
        lambda s: st.tuples(
            st.just(s),
            st.from_regex(r"[a-z_][a-z0-9_]{0,10}", fullmatch=True).filter(
                lambda k, s=s: k not in {f.name for f in fields(TABLE_CLASSES[s])} and f"{s}.{k}" not in MOVED
            ),
            st.integers(0, 5),
        ).map(
            lambda t: (
                *t,
                f"{t[0]}.{t[1]}: unknown key "
                f"(expected one of {', '.join(f.name for f in fields(TABLE_CLASSES[t[0]]))})",
            )
        )
    )


def _moved_key():
    """(old key, value, expected message): a key of the flat [solver] section, refused naming its new key."""
    return st.sampled_from(sorted(MOVED)).flatmap(
        lambda k: st.tuples(st.just(k), st.integers(0, 5), st.just(f"{k}: moved to {MOVED[k]}"))
    )


# (config dict, how the message must start): values fine alone, refused together
INCONSISTENT = st.one_of(
    st.just(
        (
            {"kernel": {"type": "imq"}, "features": {"type": "rff", "r": 10}},
            'features.type: "rff" (random Fourier features) needs kernel.type = "gaussian"',
        )
    ),
    st.just(
        (
            {"kernel": {"type": "imq"}, "features": {"type": "hermite"}},
            'features.type: "hermite" (the Gaussian kernel\'s Mercer eigenfunctions) needs kernel.type = "gaussian"',
        )
    ),
    st.just(({"features": {"type": "rff", "file": "w.npz"}}, "features.file: a weights file is read by")),
    st.integers(10_001, 100_000).map(
        lambda r: ({"features": {"type": "hermite", "r": r}}, "features.r: expected at most 10000 Hermite features")
    ),
    # the shipped network fits the Gaussian kernel with sigma = 1 (Nystrom features, the default, fit any kernel)
    st.just(({"kernel": {"type": "imq"}, "features": {"type": "neural"}}, "features.file: expected a weights file")),
    st.floats(0.01, 100)
    .filter(lambda x: x != 1.0)
    .map(
        lambda s: ({"kernel": {"sigma": s}, "features": {"type": "neural"}}, "features.file: expected a weights file")
    ),
    st.floats(1e-3, 1e8).map(
        lambda a: (
            {"problem": {"obstacles": "none", "alpha2": a}},
            'problem.alpha2: expected 0 with problem.obstacles = "none"',
        )
    ),
    st.sampled_from(L_BFGS_TABLES).map(
        lambda t: (
            _nest(t, {"iterations": 0, "gd_iterations": 0}),
            f"{t}.iterations: expected at least one primal iteration",
        )
    ),
    st.lists(st.floats(1e-300, 1e300), min_size=2, max_size=2, unique=True)
    .map(sorted)
    .map(
        lambda lo_hi: (
            _nest(ILQR, {"mu_min": lo_hi[1], "mu_max": lo_hi[0]}),
            f"{ILQR}.mu_max: expected at least {ILQR}.mu_min = {lo_hi[1]!r}, got {lo_hi[0]!r}",
        )
    ),
    st.integers(1, 500).map(
        lambda k: ({"features": {"type": "rff", "r": 2 * k + 1}}, "features.r: expected an even number")
    ),
    st.sampled_from(DYNAMICS).map(
        lambda d: (
            {"problem": {"dynamics": d, "x_mean": [0.0] * (18 - STATE_DIM[d])}},
            f"problem.x_mean: expected {STATE_DIM[d]} numbers",
        )
    ),
)
VALID_EXTRA = st.dictionaries(
    st.sampled_from(["agents", "seed", "n"]), st.integers(1, 9), max_size=2
)  # harmless valid keys beside the bad one


def _bad_name():
    return st.one_of(st.text(max_size=12).filter(lambda s: not NAME_PATTERN.fullmatch(s)), st.integers(), st.booleans())


def _merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


KINDS = ("field", "unknown", "moved", "top", "section", "cross", "name", "preset")


@st.composite
def invalid_config(draw, kinds: tuple[str, ...] = ("field", "field", *KINDS)) -> tuple[dict, str, str]:
    """(config dict with exactly one kind of defect on a valid base, how the message must start, the kind), the
    kind drawn from ``kinds``."""
    base: dict = {}
    preset = draw(st.sampled_from([None, "quadrotor"]))  # both bases have the quadrotor's 12 state dimensions
    if preset:
        base["preset"] = preset
    if extra := draw(VALID_EXTRA):
        base["problem"] = extra
    kind = draw(st.sampled_from(list(kinds)))
    if kind == "field":
        key, value = draw(_bad_field())
        return _merge(base, _nest(key, value)), expected_message(key, value, 12), kind
    if kind == "unknown":
        section, key, value, msg = draw(_unknown_key())
        return _merge(base, _nest(f"{section}.{key}", value)), msg, kind
    if kind == "moved":
        key, value, msg = draw(_moved_key())
        return _merge(base, _nest(key, value)), msg, kind
    if kind == "top":
        key = draw(
            st.from_regex(r"[a-z][a-z0-9_]{0,8}", fullmatch=True).filter(
                lambda k: k not in (*SECTIONS, "name", "preset")
            )
        )
        msg = f"{key}: unknown key (expected one of preset, name, {', '.join(SECTIONS)})"
        return base | {key: draw(st.integers() | st.text(max_size=4) | st.just({"a": 1}))}, msg, kind
    if kind == "section":  # a section, or a table inside one, that is not a table
        section = draw(st.sampled_from(list(TABLE_CLASSES)))
        value = draw(st.integers() | st.text(max_size=4) | st.lists(st.integers(), max_size=2))
        cfg = base | {section: value} if section in SECTIONS else _merge(base, _nest(section, value))
        return cfg, f"{section}: expected a table of keys ([{section}] in TOML)", kind
    if kind == "cross":
        cfg, msg = draw(INCONSISTENT)
        return _merge(base, cfg), msg, kind
    if kind == "name":
        name = draw(_bad_name())
        return base | {"name": name}, expected_name_message(name), kind
    value = draw(
        st.text(max_size=10).filter(lambda s: s not in PRESETS) | st.integers() | st.lists(st.integers(), max_size=2)
    )
    return base | {"preset": value}, "preset: unknown preset ", kind


def _literal(value: object) -> str:
    """``value`` as one inline TOML value, as a user would type it after ``--set key=``."""
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {_literal(v)}" for k, v in value.items()) + "}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_literal(v) for v in value) + "]"
    return tomli_w.dumps({"v": value}).split("=", 1)[1].strip()


# ---------------------------------------------------------------- running one case


def _assert_refused(argv: list[str], tmp: Path, allowed: set[str], start: str) -> str:
    """Refused in this process: exit 2, one line starting ``mfcx: error: START``, nothing written, no JAX."""
    out = tmp / "out"
    argv = [*argv, "--out", str(out)] if argv and argv[0] in ("solve", "reuse", "coupled") else argv
    rc, err, stdout = cli_in_process(argv)  # configure_jax reached = AssertionError
    line = assert_one_line_refusal(rc, err)
    assert line.startswith(f"mfcx: error: {start}"), (argv, start, line)
    assert stdout == "", (argv, stdout)
    assert not out.exists(), argv
    assert {p.name for p in tmp.iterdir()} <= allowed, (argv, sorted(p.name for p in tmp.iterdir()))
    assert jax.config.jax_enable_x64, "the process's float64 setting was changed"
    return line


def _tmp():
    return tempfile.TemporaryDirectory(prefix="mfcx-fuzz-")


# ---------------------------------------------------------------- the generated invalid cases


def test_generated_invalid_toml_configs():
    seen: Counter = Counter()

    @seed(SEED)
    @settings(max_examples=N_TOML, **SETTINGS)
    @given(
        case=invalid_config(), broken=st.sampled_from([None, None, None, None, "syntax", "binary", "dir", "missing"])
    )
    def check(case, broken):
        one(case, broken)

    def one(case, broken):
        cfg, start, kind = case
        seen[broken or kind] += 1
        with _tmp() as d:
            tmp = Path(d)
            path = tmp / "cfg.toml"
            if broken is None:
                path.write_text(tomli_w.dumps(cfg))
            elif broken == "syntax":
                path.write_text(tomli_w.dumps(cfg) + "\n[problem\nagents = \n")
                start = f"{path}: not valid TOML ("
            elif broken == "binary":
                path.write_bytes(b"\xff\xfe\x00garbage" + tomli_w.dumps(cfg).encode())
                start = f"{path}: not valid TOML (not UTF-8 text)"
            elif broken == "dir":
                path.mkdir()
                start = f"{path}: not a config file"
            else:
                start = f"{path}: no such config file"
            _assert_refused(["solve", str(path), "--quiet"], tmp, {"cfg.toml"}, start)

    check()
    assert sum(seen.values()) >= N_TOML  # the cases that actually ran
    for kind in sorted(set(KINDS) - set(seen)):  # a kind the draws happened to miss: a few cases of it alone

        @seed(SEED)
        @settings(max_examples=5, **SETTINGS)
        @given(case=invalid_config(kinds=(kind,)))
        def check_kind(case):
            one(case, None)

        check_kind()
    assert set(seen) == {*KINDS, "syntax", "binary", "dir", "missing"}, seen  # every kind of defect among them


def _bad_items(dim: int):
    """(``--set`` items, the last one bad, how the message must start) on a base with ``dim`` state dimensions."""
    field = _bad_field().map(lambda kv: ([f"{kv[0]}={_literal(kv[1])}"], expected_message(kv[0], kv[1], dim)))
    unknown = _unknown_key().map(lambda t: ([f"{t[0]}.{t[1]}={t[2]}"], t[3]))
    moved = _moved_key().map(lambda t: ([f"{t[0]}={t[1]}"], t[2]))
    cross = INCONSISTENT.map(lambda t: ([f"{k}={_literal(v)}" for k, v in _flatten(t[0])], t[1]))
    not_set = (
        "--set {}: unknown key (expected name, section.key or section.table.key with section one of "
        f"{', '.join(SECTIONS)})"
    )
    malformed = st.one_of(
        st.text(max_size=12)
        .filter(lambda s: "=" not in s and not s.startswith("-"))
        .map(lambda s: (s, "--set: expected key=value, got")),
        st.from_regex(r"[a-z]{1,8}(\.[a-z]{1,8}){0,3}", fullmatch=True)
        .filter(lambda k: k.split(".")[0] not in SECTIONS and k != "name")
        .map(lambda k: (f"{k}=1", not_set.format(k))),
        st.sampled_from(list(SECTIONS)).map(lambda s: (f"{s}=1", not_set.format(s))),
        st.sampled_from(SCHEMA_KEYS).map(lambda k: (f"{k}.x=1", not_set.format(f"{k}.x"))),  # 4 parts
        st.sampled_from(TABLES).map(
            lambda t: (f"{t}=1", f"{t}: expected a table of keys ([{t}] in TOML), got 1")  # a table, not a value
        ),
        st.sampled_from(
            [
                ("solver.tol=abc", "solver.tol: expected a number, got 'abc'"),  # not TOML: the bare string
                ("problem.n=[1,2", "problem.n: expected an integer, got '[1,2'"),
                ("problem.x_mean=nan", "problem.x_mean: expected a list of numbers, got nan"),
                ("solver.tol=0.5\nsolver.x=1", "solver.tol: expected a number, got"),  # one value, not two lines
            ]
        ),
        _bad_name().map(lambda n: (f"name={_literal(n)}", expected_name_message(n))),
    ).map(lambda t: ([t[0]], t[1]))
    valid = st.lists(st.sampled_from(["problem.agents=5", "solver.tol=0.3", "problem.n=8"]), max_size=2)
    return st.tuples(valid, st.one_of(field, unknown, moved, cross, malformed)).map(
        lambda t: (t[0] + t[1][0], t[1][1])
    )  # bad last: it wins


def test_generated_invalid_set_overrides():
    seen: Counter = Counter()

    @seed(SEED)
    @settings(max_examples=N_SET, **SETTINGS)
    @given(
        base=st.sampled_from(list(PRESETS)).flatmap(
            lambda b: st.tuples(st.just(b), _bad_items(PRESETS[b].problem.state_dim))
        ),
        cmd=st.sampled_from(["solve", "solve", "coupled"]),
    )
    def check(base, cmd):
        preset, (items, start) = base
        seen[cmd, preset] += 1
        argv = [cmd, preset, "--quiet"]
        for item in items:
            argv += ["--set", item]
        with _tmp() as d:
            _assert_refused(argv, Path(d), set(), start)

    check()
    assert sum(seen.values()) >= N_SET
    assert len(seen) == 4, seen  # both commands on both presets


@pytest.mark.parametrize("key", FIELD_KEYS)
def test_every_field_refuses_its_bad_values(key):
    """Each field of the schema on its own, so that none is left to chance: the message names it."""
    seen = []

    @seed(SEED)
    @settings(max_examples=N_PER_FIELD, **SETTINGS)
    @given(value=bad_value(key), preset=st.sampled_from(list(PRESETS)))
    def check(value, preset):
        seen.append(value)
        start = expected_message(key, value, PRESETS[preset].problem.state_dim)
        with _tmp() as d:
            _assert_refused(["solve", preset, "--quiet", "--set", f"{key}={_literal(value)}"], Path(d), set(), start)
        with pytest.raises(ValueError) as info:  # the same through a parsed TOML table
            from_dict(_nest(key, value), PRESETS[preset])
        assert str(info.value).startswith(start), (str(info.value), start)

    check()
    assert len(seen) >= N_PER_FIELD


def test_generated_bad_arguments():
    seen: Counter = Counter()
    commands = st.sampled_from(["solve", "coupled"])
    bad = st.one_of(
        st.tuples(commands, st.just("--agents"), st.integers(max_value=0).map(str)),
        st.tuples(commands, st.just("--agents"), st.sampled_from(["x", "1.5", "1e3", "", "two"])),
        st.tuples(commands, st.just("--seed"), st.integers(max_value=-1).map(str)),
        st.tuples(commands, st.just("--seed"), st.integers(min_value=2**31).map(str)),
        st.tuples(
            st.just("coupled"),
            st.just("--form"),
            st.text(max_size=6).filter(lambda s: s not in ("exact", "expanded") and not s.startswith("-")),
        ),
        st.tuples(commands, st.sampled_from(["--bogus", "--agent-count", "--frobnicate"]), st.just("1")),
    )

    def expected(cmd: str, flag: str, value: str, preset: str) -> str:
        """Argument errors come first (argparse), then the config named (an unknown preset), then its fields."""
        if flag not in ("--agents", "--seed", "--form"):
            return f"mfcx: unrecognized arguments: {flag} {value}"
        if flag == "--form":
            return f"mfcx {cmd}: argument --form: invalid choice: {value!r} (choose from 'exact', 'expanded')"
        try:
            number = int(value)
        except ValueError:
            return f"mfcx {cmd}: argument {flag}: invalid int value: {value!r}"
        if preset not in PRESETS:
            return f"preset: unknown preset or config file {preset!r} (presets: {PRESET_LIST})"
        lo, hi = INTS["problem.agents" if flag == "--agents" else "problem.seed"]
        return f"problem.{flag[2:]}: expected an integer from {lo} to {hi}, got {number}"

    @seed(SEED)
    @settings(max_examples=N_ARGS, **SETTINGS)
    @given(case=bad, preset=st.sampled_from([*PRESETS, "nope-preset"]))
    def check(case, preset):
        cmd, flag, value = case
        seen[flag if flag in ("--agents", "--seed", "--form") else "unknown flag"] += 1
        with _tmp() as d:
            _assert_refused([cmd, preset, "--quiet", flag, value], Path(d), set(), expected(cmd, flag, value, preset))

    check()
    assert sum(seen.values()) >= N_ARGS and len(seen) == 4, seen
    for argv, start in (
        (["frobnicate"], "mfcx: argument command: invalid choice: 'frobnicate' (choose from 'presets', 'solve'"),
        ([], "mfcx: the following arguments are required: command"),
        (["solve"], "solve: expected a preset name or a .toml config (or --resume RUN_DIR)"),
        (["reuse"], "reuse: expected RUN_DIR and --agents N"),
        (["solve", "nope-preset"], "preset: unknown preset or config file 'nope-preset'"),
        (["experiment", "nope"], "experiment: unknown experiment 'nope' (expected one of "),
    ):
        with _tmp() as d:
            _assert_refused(argv, Path(d), set(), start)


def test_generated_bad_run_dirs_for_reuse():
    seen: Counter = Counter()

    @seed(SEED)
    @settings(max_examples=N_REUSE, **SETTINGS)
    @given(
        kind=st.sampled_from(["missing", "file", "empty", "config-dir", "config"]),
        case=invalid_config(),
        agents=st.sampled_from(["4", "0", "-3"]),
    )
    def check(kind, case, agents):
        seen[kind] += 1
        cfg, start, _ = case
        with _tmp() as d:
            tmp = Path(d)
            run = tmp / "run"
            if kind == "file":
                run.write_text("not a run")
            elif kind != "missing":
                run.mkdir()
            if kind == "config-dir":
                (run / "config.toml").mkdir()
            if kind == "config":
                (run / "config.toml").write_text(tomli_w.dumps(cfg))  # its defect comes first, before --agents
            else:
                start = f"{run}: not a run directory (no config.toml)"
            _assert_refused(["reuse", str(run), "--agents", agents, "--quiet"], tmp, {"run"}, start)

    check()
    assert sum(seen.values()) >= N_REUSE and len(seen) == 5, seen


# ---------------------------------------------------------------- the generated VALID cases

FINITE = {"allow_nan": False, "allow_infinity": False}
POSITIVE_VALUE = st.one_of(  # floats > 0 from the smallest subnormal up, and integers (read as floats)
    st.floats(min_value=0.0, exclude_min=True, **FINITE), st.integers(1, 2**63 - 1), st.sampled_from([5e-324, 1e300])
)
NONNEGATIVE_VALUE = st.one_of(st.floats(min_value=0.0, **FINITE), st.integers(0, 2**63 - 1), st.sampled_from([0, -0.0]))


def _above(bound: float):
    """Numbers > ``bound`` (finite floats from the next one up, and integers)."""
    return st.one_of(
        st.floats(min_value=bound, exclude_min=True, **FINITE),
        st.integers(math.floor(bound) + 1, 2**63 - 1),
        st.sampled_from([math.nextafter(bound, math.inf), 1e300]),
    )


def _at_least(bound: float):
    """Numbers >= ``bound`` > 0 (``bound`` itself, finite floats above it, and integers when one fits)."""
    ints = st.integers(math.ceil(bound), 2**63 - 1) if bound <= 2**63 - 1 else st.nothing()
    return st.one_of(st.just(bound), st.floats(min_value=bound, **FINITE), ints)


def _at_most(bound: float):
    """Numbers > 0 and <= ``bound`` (``bound`` itself, finite floats between, and integers when one fits)."""
    ints = st.integers(1, math.floor(bound)) if bound >= 1 else st.nothing()
    edges = st.sampled_from([bound, 5e-324, math.nextafter(bound, 0.0)])
    return st.one_of(edges, st.floats(min_value=0.0, max_value=bound, exclude_min=True), ints)


def _int_in(lo: int, hi: int):
    return st.one_of(st.sampled_from([lo, hi]), st.integers(lo, hi))


def _vector(d: int):
    return st.lists(st.one_of(st.floats(**FINITE), st.integers(-(10**6), 10**6)), min_size=d, max_size=d)


@st.composite
def valid_overrides(draw, base: RunConfig, weights: str) -> tuple[dict, dict]:
    """(overrides, expected): overrides ``{section: {key: value}}`` (and maybe ``name``) of a VALID config on ``base``
    (each field keeps base's value or takes one drawn inside its documented range, the cross-field rules holding
    for the result) and the full config they must give (``dataclasses.asdict`` form: ints read as floats where a
    field is a float, lists as tuples of floats). ``weights``: an existing file, for ``features.file``."""
    expected = base.to_dict()
    over: dict = {s: {} for s in SECTIONS}
    touched = set()

    def table(d: dict, key: str) -> tuple[dict, str]:
        """The table of ``d`` that holds the dotted ``key`` (made when missing), and the key's last part."""
        *parts, name = key.split(".")
        for part in parts:
            d = d.setdefault(part, {})
        return d, name

    def value(key: str) -> object:
        d, k = table(expected, key)
        return d[k]

    def field(key: str, strategy, keep: bool = True):
        touched.add(key)
        if not (keep and draw(st.booleans())):
            v = draw(strategy)
            o, k = table(over, key)
            o[k] = v
            e, _ = table(expected, key)
            old = e[k]
            e[k] = tuple(map(float, v)) if isinstance(old, tuple) else float(v) if isinstance(old, float) else v
        return value(key)

    d = STATE_DIM[field("problem.dynamics", st.sampled_from(DYNAMICS))]
    for key in VECTORS:
        field(key, _vector(d), keep=len(value(key)) == d)
    for key in POSITIVE:
        if key != f"{ILQR}.mu_max":
            field(key, POSITIVE_VALUE)
    for key, bound in ABOVE.items():
        field(key, _above(bound))
    for key, bound in AT_LEAST.items():
        field(key, _at_least(bound))
    for key, bound in AT_MOST.items():
        field(key, _at_most(bound))
    for key in NONNEGATIVE:
        if key != "problem.alpha2":
            field(key, NONNEGATIVE_VALUE)
    budgets = [f"{t}.{k}" for t in L_BFGS_TABLES for k in ("iterations", "gd_iterations")]
    for key, (lo, hi) in INTS.items():
        if key != "features.r" and key not in budgets:
            field(key, _int_in(lo, hi))
    for key in ("problem.scheme", "solver.precision", "problem.obstacles", "kernel.type"):
        field(key, st.sampled_from(CHOICES[key]))
    for key in ("solver.primal", "solver.outer"):  # the tables of the names not chosen are validated all the same
        field(key, st.sampled_from(CHOICES[key]))
    field("solver.stop", st.sampled_from(CHOICES["solver.stop"]))
    field("solver.finish", st.sampled_from(CHOICES["solver.finish"]))
    field("solver.precondition", st.sampled_from(CHOICES["solver.precondition"]))
    field(f"{JACOBI}.metric", st.sampled_from(CHOICES[f"{JACOBI}.metric"]))
    field("solver.lbfgs.search", st.sampled_from(CHOICES["solver.lbfgs.search"]))
    field("backend.type", st.sampled_from(CHOICES["backend.type"]))
    field(ADDRESS, st.sampled_from(["", "auto", "10.0.0.1:6379", "ray://head:10001"]))
    for key in (f"{FALLBACK}.first", f"{FALLBACK}.then", f"{SWITCH}.first", f"{SWITCH}.then"):  # twice allowed
        field(key, st.sampled_from(CHOICES[key]))
    # the cross-field rules, on the values chosen so far
    if expected["problem"]["obstacles"] == "none":
        field("problem.alpha2", st.sampled_from([0, 0.0]), keep=expected["problem"]["alpha2"] == 0)
    else:
        field("problem.alpha2", NONNEGATIVE_VALUE)
    mu_min = value(f"{ILQR}.mu_min")
    field(f"{ILQR}.mu_max", _at_least(mu_min), keep=value(f"{ILQR}.mu_max") >= mu_min)
    gaussian = expected["kernel"]["type"] == "gaussian"
    kinds = ("nystrom", "neural", "rff", "hermite") if gaussian else ("nystrom", "neural")
    kind = field("features.type", st.sampled_from(kinds), keep=expected["features"]["type"] in kinds)
    if kind == "rff":
        field("features.r", st.integers(1, 50_000).map(lambda k: 2 * k), keep=expected["features"]["r"] % 2 == 0)
        field("features.file", st.just(""), keep=not expected["features"]["file"])  # only the network reads one
    elif kind == "hermite":
        field("features.r", _int_in(2, 10_000), keep=expected["features"]["r"] <= 10_000)
        field("features.file", st.just(""), keep=not expected["features"]["file"])
    elif kind == "nystrom":  # any kernel, any r; no weights file (refused: it is the network's)
        field("features.r", _int_in(2, 100_000))
        field("features.file", st.just(""), keep=not expected["features"]["file"])
    else:
        field("features.r", _int_in(2, 100_000))
        if gaussian and expected["kernel"]["sigma"] == 1.0:  # the shipped weights fit
            field("features.file", st.sampled_from(["", weights]))
        else:
            field("features.file", st.just(weights), keep=bool(expected["features"]["file"]))
    for key in BOOLS:
        field(key, st.booleans())
    if "problem.x0_file" in PATHS:  # "" (draw from rho_0): given states are read and counted, see test_x0.py
        field("problem.x0_file", st.just(""))
    for t in L_BFGS_TABLES:
        iterations = field(f"{t}.iterations", _int_in(0, 1_000_000))
        field(
            f"{t}.gd_iterations",
            _int_in(int(iterations == 0), 10_000_000),
            keep=iterations + value(f"{t}.gd_iterations") >= 1,
        )
    for key in STEPS:
        field(key, st.lists(POSITIVE_VALUE, min_size=1, max_size=64))
    if draw(st.booleans()):
        over["name"] = expected["name"] = draw(st.from_regex(NAME_PATTERN, fullmatch=True))
    assert touched == set(FIELD_KEYS), set(FIELD_KEYS) ^ touched  # a new field needs its valid values here
    return {k: v for k, v in over.items() if v}, expected


def _accepts(argv: list[str], out: Path) -> RunConfig:
    """The config ``mfcx ARGV`` resolved, once it got as far as configuring JAX (stopped there: nothing solved)."""
    seen = []
    check = cli._check_features_file

    def record(cfg):
        seen.append(cfg)
        check(cfg)

    with mock.patch.object(cli, "_check_features_file", side_effect=record):
        rc, err, stdout = cli_in_process([*argv, "--out", str(out), "--quiet"], jax="accept")
    assert isinstance(rc, JaxReached), (argv, rc, err)
    assert err == "" and stdout == "" and not out.exists(), (argv, err, stdout)
    assert len(seen) == 1 and rc.precision == seen[0].solver.precision, (argv, seen)
    return seen[0]


def _round_trips(cfg: RunConfig, path: Path) -> None:
    path.write_text(cfg.to_toml())
    assert load_toml(path, PRESETS) == cfg


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> str:
    """A file to name in ``features.file`` (existence is all the validation checks; it is read when solving)."""
    path = tmp_path_factory.mktemp("weights") / "features.npz"
    path.write_bytes(b"read only when solving")
    return str(path)


def test_generated_valid_toml_configs_are_accepted_and_round_trip(weights):
    seen: Counter = Counter()
    bases = {None: RunConfig(), **PRESETS}

    @seed(SEED)
    @settings(max_examples=N_VALID_TOML, **SETTINGS)
    @given(
        case=st.sampled_from(list(bases)).flatmap(lambda b: st.tuples(st.just(b), valid_overrides(bases[b], weights))),
        cmd=st.sampled_from(["solve", "coupled"]),
    )
    def check(case, cmd):
        base, (over, expected) = case
        seen[base] += 1
        with _tmp() as d:
            path = Path(d) / "cfg.toml"
            path.write_text(tomli_w.dumps(over if base is None else {"preset": base, **over}))
            cfg = _accepts([cmd, str(path)], Path(d) / "out")
            assert cfg.to_dict() == expected
            _round_trips(cfg, Path(d) / "resolved.toml")

    check()
    assert sum(seen.values()) >= N_VALID_TOML and len(seen) == len(bases), seen


def test_generated_valid_argument_lists_are_accepted_and_round_trip(weights):
    seen: Counter = Counter()

    @seed(SEED)
    @settings(max_examples=N_VALID_SET, **SETTINGS)
    @given(
        case=st.sampled_from(list(PRESETS)).flatmap(
            lambda b: st.tuples(st.just(b), valid_overrides(PRESETS[b], weights))
        ),
        cmd=st.sampled_from(["solve", "coupled"]),
        flags=st.sampled_from(["--set", "--agents/--seed"]),
        order=st.randoms(use_true_random=False),
        stale=st.booleans(),
    )
    def check(case, cmd, flags, order, stale):
        base, (over, expected) = case
        problem = dict(over.get("problem", {}))
        argv = [cmd, base]
        if flags == "--agents/--seed":  # the two flags instead of their --set keys
            for key in ("agents", "seed"):
                if key in problem:
                    argv += [f"--{key}", str(problem.pop(key))]
        sections = {s: kv for s, kv in (over | {"problem": problem}).items() if s in SECTIONS}
        items = [f"{k}={_literal(v)}" for k, v in _flatten(sections)]  # section.key and section.table.key
        if "name" in over:
            items.append(f"name={_literal(over['name'])}")
        order.shuffle(items)
        if stale and items:  # an earlier value of a key is overridden by its last one, even an invalid one
            items.insert(0, items[-1].split("=", 1)[0] + "=0")
        seen[flags, stale and bool(items)] += 1
        for item in items:
            argv += ["--set", item]
        with _tmp() as d:
            cfg = _accepts(argv, Path(d) / "out")
            assert cfg.to_dict() == expected, argv
            _round_trips(cfg, Path(d) / "resolved.toml")

    check()
    assert sum(seen.values()) >= N_VALID_SET and len(seen) == 4, seen


# ---------------------------------------------------------------- the schema itself


@pytest.mark.parametrize(
    "data,fragment",
    [
        ({"problem": {"mass": -1.0}}, "problem.mass: expected a finite number > 0, got -1.0"),
        ({"problem": {"n": 0}}, "problem.n: expected an integer from 1 to 100000, got 0"),
        ({"problem": {"agents": 2.5}}, "problem.agents: expected an integer, got 2.5"),
        ({"kernel": {"alpha1": math.nan}}, "kernel.alpha1: expected a finite number, got nan"),
        ({"problem": {"target": [0, 0, 7]}}, "problem.target: expected 12 numbers (the state dimension"),
        ({"problem": {"dynamics": "double-integrator"}}, "problem.x_mean: expected 6 numbers"),
        ({"problem": {"oops": 1}}, "problem.oops: unknown key (expected one of dynamics, mass"),
        (
            {"oops": {}},
            "oops: unknown key (expected one of preset, name, problem, kernel, features, expansion, solver, backend)",
        ),
        ({"problem": 3}, "problem: expected a table"),
        ({"name": "../../etc"}, "name: expected 1 to 100 letters"),
        ({"kernel": {"type": "imq"}, "features": {"type": "rff"}}, 'needs kernel.type = "gaussian"'),
        ({"problem": {"alpha2": 5.0}}, 'problem.alpha2: expected 0 with problem.obstacles = "none"'),
        ({"solver": {"lbfgs": {"iterations": 0}}}, "solver.lbfgs.iterations: expected at least one primal iteration"),
        (
            {"solver": {"zoom_lbfgs": {"iterations": 0}}},
            "solver.zoom_lbfgs.iterations: expected at least one primal iteration",
        ),
        ({"solver": {"lbfgs": {"steps": []}}}, "solver.lbfgs.steps: expected a list of 1 to 64 positive"),
        (
            {"solver": {"primal": "newton"}},
            "solver.primal: expected one of auto, lbfgs, zoom_lbfgs, ilqr, switch, got 'newton'",
        ),
        (
            {"solver": {"ilqr": {"iterations": 0}}},
            "solver.ilqr.iterations: expected an integer from 1 to 1000000, got 0",
        ),
        ({"solver": {"ilqr": {"steps": []}}}, "solver.ilqr.steps: expected a list of 1 to 64 positive"),
        (
            {"solver": {"ilqr": {"mu_min": 1.0, "mu_max": 0.5}}},
            "solver.ilqr.mu_max: expected at least solver.ilqr.mu_min = 1.0, got 0.5",
        ),
        ({"solver": {"ilqr": {"mu_factor": 1}}}, "solver.ilqr.mu_factor: expected a finite number > 1, got 1.0"),
        ({"solver": {"ilqr": {"mu_factor": -2.0}}}, "solver.ilqr.mu_factor: expected a finite number > 1, got -2.0"),
        (
            {"solver": {"outer": "reuse"}},  # not by config
            "solver.outer: expected one of fallback, anderson, jacobi, proximal, newton, got 'reuse'",
        ),
        ({"solver": {"anderson": {"gamma": 0.0}}}, "solver.anderson.gamma: expected a finite number > 0, got 0.0"),
        ({"solver": {"anderson": {"memory": 0}}}, "solver.anderson.memory: expected an integer from 1 to 100, got 0"),
        (
            {"solver": {"anderson": {"memory": 101}}},
            "solver.anderson.memory: expected an integer from 1 to 100, got 101",
        ),
        ({"solver": {"anderson": {"memory": 2.0}}}, "solver.anderson.memory: expected an integer, got 2.0"),
        (
            {"solver": {"anderson": {"restart": 0.99}}},
            "solver.anderson.restart: expected a finite number >= 1, got 0.99",
        ),
        ({"solver": {"anderson": {"restart": 0}}}, "solver.anderson.restart: expected a finite number >= 1, got 0.0"),
        (
            {"solver": {"anderson": {"regularisation": -1e-8}}},
            "solver.anderson.regularisation: expected a finite number > 0, got -1e-08",
        ),
        (
            {"solver": {"anderson": "x"}},
            "solver.anderson: expected a table of keys ([solver.anderson] in TOML), got 'x'",
        ),
        ({"solver": {"jacobi": {"weight": 0}}}, "solver.jacobi.weight: expected a finite number > 0, got 0.0"),
        (
            {"solver": {"jacobi": {"shrink": 1.5}}},
            "solver.jacobi.shrink: expected a finite number > 0 and <= 1, got 1.5",
        ),
        ({"solver": {"jacobi": {"shrink": 0}}}, "solver.jacobi.shrink: expected a finite number > 0 and <= 1, got 0.0"),
        ({"solver": {"jacobi": {"shrink": math.inf}}}, "solver.jacobi.shrink: expected a finite number, got inf"),
        ({"solver": {"jacobi": {"grow": 0.5}}}, "solver.jacobi.grow: expected a finite number >= 1, got 0.5"),
        ({"solver": {"jacobi": {"restart": 0.9}}}, "solver.jacobi.restart: expected a finite number >= 1, got 0.9"),
        ({"solver": {"jacobi": {"restart": True}}}, "solver.jacobi.restart: expected a number, got True"),
        (
            {"solver": {"jacobi": {"min_weight": -1e-3}}},
            "solver.jacobi.min_weight: expected a finite number > 0, got -0.001",
        ),
        (
            {"solver": {"jacobi": {"step": 1}}},
            "solver.jacobi.step: unknown key (expected one of weight, shrink, grow, restart, min_weight, metric)",
        ),
        (
            {"solver": {"fallback": {"first": "fallback"}}},  # not itself
            "solver.fallback.first: expected one of anderson, jacobi, proximal, newton, got 'fallback'",
        ),
        (
            {"solver": {"fallback": {"then": "reuse"}}},
            "solver.fallback.then: expected one of anderson, jacobi, proximal, newton, got 'reuse'",
        ),
        ({"solver": {"fallback": {"then": 2}}}, "solver.fallback.then: expected a string, got 2"),
        (
            {"solver": {"fallback": {"patience": 0}}},
            "solver.fallback.patience: expected an integer from 1 to 1000000, got 0",
        ),
        ({"solver": {"fallback": {"patience": 2.0}}}, "solver.fallback.patience: expected an integer, got 2.0"),
        (
            {"solver": {"fallback": {"progress": 1.5}}},
            "solver.fallback.progress: expected a finite number > 0 and <= 1, got 1.5",
        ),
        (
            {"solver": {"fallback": {"progress": -0.5}}},
            "solver.fallback.progress: expected a finite number > 0 and <= 1, got -0.5",
        ),
        ({"solver": {"fallback": {"restart": 1}}}, "solver.fallback.restart: expected true or false, got 1"),
        ({"solver": {"fallback": {"restart": "yes"}}}, "solver.fallback.restart: expected true or false, got 'yes'"),
        (
            {"solver": {"fallback": []}},
            "solver.fallback: expected a table of keys ([solver.fallback] in TOML), got ()",
        ),
        ({"solver": {"gamma": 3.0}}, "solver.gamma: moved to solver.proximal.gamma"),
        ({"solver": {"lbfgs": 3}}, "solver.lbfgs: expected a table of keys ([solver.lbfgs] in TOML), got 3"),
        ({"features": {"centred": 1}}, "features.centred: expected true or false, got 1"),
        ({"preset": 3}, "preset: expected a preset name"),
    ],
)
def test_schema_messages(data, fragment):
    with pytest.raises(ValueError) as info:
        from_dict(data, PRESETS["quadrotor"])
    assert fragment in str(info.value) and "\n" not in str(info.value), str(info.value)


@pytest.mark.parametrize(
    "table,values,fragment",
    [
        ("jacobi", {"shrink": 2.0}, "solver.jacobi.shrink: expected a finite number > 0 and <= 1, got 2.0"),
        ("jacobi", {"grow": True}, "solver.jacobi.grow: expected a finite number >= 1, got True"),
        ("jacobi", {"weight": math.nan}, "solver.jacobi.weight: expected a finite number > 0, got nan"),
        (
            "fallback",
            {"first": "fallback"},
            "solver.fallback.first: expected one of anderson, jacobi, proximal, newton",
        ),
        ("fallback", {"patience": True}, "solver.fallback.patience: expected an integer from 1 to 1000000, got True"),
        ("fallback", {"progress": 0.0}, "solver.fallback.progress: expected a finite number > 0 and <= 1, got 0.0"),
        ("fallback", {"restart": 1}, "solver.fallback.restart: expected true or false, got 1"),
        ("fallback", {"restart": None}, "solver.fallback.restart: expected true or false, got None"),
    ],
)
def test_outer_tables_built_in_python_refuse_the_same_way(table, values, fragment):
    """The settings classes themselves (built in Python, no TOML type check before them) name the field too."""
    cls = OUTERS[table].config
    with pytest.raises(ValueError) as info:
        cls(**values)
    assert str(info.value).startswith(fragment) and "\n" not in str(info.value), str(info.value)
    edge = {"jacobi": {"shrink": 1, "grow": 1, "restart": 1}, "fallback": {"progress": 1, "patience": 1}}[table]
    assert all(getattr(cls(**edge), k) == v for k, v in edge.items())  # the bounds themselves are allowed


def test_fields_that_change_together_may_be_set_together():
    di = [f"problem.x_mean={[0.0] * 6}", f"problem.target={[0, 0, 7, 0, 0, 0]}"]
    cfg = apply_overrides(PRESETS["quadrotor"], ["problem.dynamics=double-integrator", *di])
    assert cfg.problem.state_dim == 6 and len(cfg.problem.target) == 6
    cfg = apply_overrides(PRESETS["double-integrator"], ["problem.obstacles=none", "problem.alpha2=0", "name=di-free"])
    assert cfg.problem.obstacles == "none" and cfg.name == "di-free"
    assert apply_overrides(cfg, []) is cfg
    assert from_dict({}, cfg) == cfg


def test_presets_and_their_toml_round_trip(tmp_path):
    for name, cfg in PRESETS.items():
        path = tmp_path / f"{name}.toml"
        path.write_text(cfg.to_toml())
        assert load_toml(path, PRESETS) == cfg


@pytest.mark.parametrize("name", [*PRIMALS, *OUTERS])
def test_config_tables_have_the_fields_of_their_solvers(name):
    """A solver's table holds the solver's own fields, in its order and with its defaults, but the per-agent primal
    ``tol`` (0 from a config: every agent spends its budget), the descent loop's ``quiet`` (from a config, the
    solve's ``solver.tol``) and L-BFGS's ``precondition`` (a matrix a reuse computes from its source run's solved
    agents, by ``solver.precondition``): the two cannot drift apart."""
    choice = (PRIMALS | OUTERS)[name]
    cls = choice.build.target()
    nested = getattr(choice.build, "nested", ())  # fields naming another loop (solver): its class, from its table
    named = PRIMALS if getattr(choice.build, "primal", False) else OUTERS
    mine = [(f.name, named[f.default].build.target() if f.name in nested else f.default) for f in fields(choice.config)]
    theirs = [
        (f.name, f.default_factory if f.name in nested else f.default)
        for f in fields(cls)
        if f.name not in ("tol", "quiet", "precondition")
    ]
    assert mine == theirs, (name, cls)
    assert choice.build(choice.config()).describe() == cls().describe()  # the table's defaults: the class's


@pytest.mark.parametrize("outer", list(OUTERS))
@pytest.mark.parametrize("primal", list(PRIMALS))
def test_build_solver_builds_the_chosen_solver_from_its_table(primal, outer):
    import mfcx

    table = {
        "lbfgs": ["steps=[1.0, 0.3]"],
        "zoom_lbfgs": ["linesearch_steps=7"],
        "ilqr": ["steps=[1.0, 0.1]", "mu_min=1e-4", "mu_max=1e4", "mu_factor=4", "ladder=3"],
        "switch": ['first="zoom_lbfgs"', 'then="lbfgs"', "after=3"],
    }[primal]
    mine = [f"solver.primal={primal}", *(f"solver.{primal}.{t}" for t in table)]
    mine += ["solver.lbfgs.iterations=5", "solver.zoom_lbfgs.iterations=6"] if primal == "switch" else []
    mine += [f"solver.{primal}.iterations=4"] if primal != "switch" else []
    # every outer table set, with different values: the chosen one is built from its own table only (a fallback's
    # two loops from theirs)
    anderson = ["gamma=4", "memory=7", "restart=1", "regularisation=1e-6"]  # restart = 1: the bound itself
    jacobi = ["weight=0.8", "shrink=1", "grow=1", "restart=1", "min_weight=1e-4", 'metric="kernel"']  # bounds
    fallback = ["first=proximal", "then=jacobi", "patience=3", "progress=1", "restart=false"]  # progress: the bound
    newton = ["damping=1", "grow=1", "min_damping=0.2", "cg=9", "gamma=6"]  # damping, grow: the bounds
    outers = [
        "solver.proximal.gamma=3",
        *(f"solver.newton.{t}" for t in newton),
        *(f"solver.anderson.{t}" for t in anderson),
        *(f"solver.jacobi.{t}" for t in jacobi),
        *(f"solver.fallback.{t}" for t in fallback),
    ]
    common = ["solver.tol=0.25", "solver.max_outer=7", "solver.chunk=8"]
    cfg = apply_overrides(PRESETS["quadrotor"], [*mine, f"solver.outer={outer}", *outers, *common])
    solver = build_solver(cfg.solver)
    want = {
        "lbfgs": mfcx.LBFGS(iterations=4, steps=(1.0, 0.3)),
        "zoom_lbfgs": mfcx.ZoomLBFGS(iterations=4, linesearch_steps=7),
        "ilqr": mfcx.ILQR(iterations=4, steps=(1.0, 0.1), mu_min=1e-4, mu_max=1e4, mu_factor=4.0, tol=0.0, ladder=3),
        # a switch's two solvers, each from its own table
        "switch": mfcx.Switch(first=mfcx.ZoomLBFGS(iterations=6), then=mfcx.LBFGS(iterations=5), after=3),
    }
    want_outer = {
        "proximal": mfcx.ProximalDual(gamma=3.0),
        "anderson": mfcx.AndersonDual(gamma=4.0, memory=7, restart=1.0, regularisation=1e-6),
        "jacobi": mfcx.ProximalJacobi(weight=0.8, shrink=1.0, grow=1.0, restart=1.0, min_weight=1e-4, metric="kernel"),
        "newton": mfcx.NewtonDual(damping=1.0, grow=1.0, min_damping=0.2, cg=9, gamma=6.0),
    }
    want_outer["fallback"] = mfcx.Fallback(
        first=want_outer["proximal"], then=want_outer["jacobi"], patience=3, progress=1.0, restart=False
    )
    assert type(solver.outer) is type(want_outer[outer])
    assert solver.primal.describe() == want[primal].describe()
    assert solver.outer.describe() == want_outer[outer].describe()
    assert (solver.tol, solver.max_outer, solver.chunk) == (0.25, 7, 8)
    # solver.outer not given: the default outer loop, "fallback", from its table (its loops from theirs)
    cfg = apply_overrides(PRESETS["quadrotor"], [*mine, *outers])
    assert cfg.solver.outer == "fallback"
    assert build_solver(cfg.solver).outer.describe() == want_outer["fallback"].describe()
    # the fallback's own defaults, anderson then jacobi, each from its table
    cfg = apply_overrides(
        PRESETS["quadrotor"], [*mine, *outers, *(f"solver.fallback.{t}" for t in ("first=anderson", "then=jacobi"))]
    )
    want = mfcx.Fallback(
        first=want_outer["anderson"], then=want_outer["jacobi"], patience=3, progress=1.0, restart=False
    )
    assert build_solver(cfg.solver).outer.describe() == want.describe()
    # the presets build the solvers they always did, and the default outer loop with its defaults
    # the double integrator names iLQR, the solve's and the reuse's; the paper's L-BFGS table is one key away
    di = PRESETS["double-integrator"].solver
    assert build_solver(di).primal.describe() == mfcx.ILQR().describe()
    assert build_solver(di, reuse=True).primal.describe() == mfcx.ILQR().describe()
    paper = build_solver(apply_overrides(PRESETS["double-integrator"], ["solver.primal=lbfgs"]).solver).primal
    assert paper.describe() == mfcx.LBFGS(iterations=250, gd_iterations=750).describe()
    assert build_solver(PRESETS["quadrotor"].solver).primal.describe() == mfcx.LBFGS(iterations=20).describe()
    # primal = "auto" (the quadrotor's and the default): a reuse runs L-BFGS with the preset's table, then iLQR
    quad_reuse = build_solver(PRESETS["quadrotor"].solver, reuse=True).primal
    assert quad_reuse.describe() == mfcx.Switch(first=mfcx.LBFGS(iterations=20)).describe()
    assert quad_reuse.describe()["then"] == mfcx.ILQR().describe() and quad_reuse.describe()["after"] == 10
    for named in ("lbfgs", "ilqr"):  # a primal solver named is the solve's and the reuse's
        cfg = apply_overrides(PRESETS["quadrotor"], [f"solver.primal={named}"]).solver
        assert build_solver(cfg, reuse=True).primal.describe() == build_solver(cfg).primal.describe()
        assert type(build_solver(cfg).primal).__name__ == {"lbfgs": "LBFGS", "ilqr": "ILQR"}[named]
    assert [p.solver.primal for p in PRESETS.values()] == ["auto", "ilqr"]
    for preset in PRESETS.values():
        assert build_solver(preset.solver).outer.describe() == mfcx.Fallback().describe()
        assert mfcx.Fallback().describe()["first"] == mfcx.AndersonDual().describe()
        assert mfcx.Fallback().describe()["then"] == mfcx.ProximalJacobi().describe()


def test_a_table_given_in_part_keeps_the_base_values(tmp_path):
    path = tmp_path / "cfg.toml"
    path.write_text('preset = "double-integrator"\n[solver.lbfgs]\niterations = 3\n')
    di = PRESETS["double-integrator"]
    want = replace(di, solver=replace(di.solver, lbfgs=replace(di.solver.lbfgs, iterations=3)))
    assert load_toml(path, PRESETS) == want
    assert apply_overrides(di, ["solver.lbfgs.iterations=3"]) == want
    assert apply_overrides(di, ["solver.lbfgs={iterations = 3}"]) == want  # an inline table, in part too


@pytest.mark.parametrize("old", sorted(MOVED))
def test_moved_keys_name_their_new_key(old, tmp_path):
    """The flat [solver] keys of older configs: one line naming the new key, in TOML and in --set."""
    start = f"{old}: moved to {MOVED[old]}"
    path = tmp_path / "old.toml"
    path.write_text(tomli_w.dumps(_nest(old, 1)))
    with pytest.raises(ValueError) as info:
        load_toml(path, PRESETS)
    assert str(info.value).startswith(start) and "\n" not in str(info.value), str(info.value)
    rc, err, _ = cli_in_process(["solve", "quadrotor", "--set", f"{old}=1", "--out", str(tmp_path / "out")])
    assert_one_line_refusal(rc, err, start)


def test_config_file_refusals(tmp_path):
    big = tmp_path / "big.toml"
    big.write_bytes(b"# " + b"x" * (2 * 1024**2) + b"\n")
    cases = {
        tmp_path / "nope.toml": "no such config file",
        tmp_path: "not a config file",
        big: "larger than",
    }
    deep = tmp_path / "deep.toml"
    deep.write_text("v = " + "[" * 100_000 + "]" * 100_000 + "\n")
    cases[deep] = str(deep)
    for path, fragment in cases.items():
        with pytest.raises(ValueError, match=fragment):
            load_toml(path, PRESETS)


# ---------------------------------------------------------------- named cases, in process and (two) for real


def _named_cases(tmp_path: Path) -> list[tuple[list[str], str]]:
    syntax = tmp_path / "syntax.toml"
    syntax.write_text('preset = "quadrotor"\n[problem\nagents = 3\n')
    garbage = tmp_path / "garbage.toml"
    garbage.write_bytes(bytes(range(256)) * 8)
    (tmp_path / "dir.toml").mkdir()
    wrong = tmp_path / "wrong.toml"
    wrong.write_text(tomli_w.dumps({"problem": {"x_mean": [0.0, 1.0]}}))
    return [
        (["solve", str(syntax)], f"{syntax}: not valid TOML"),
        (["solve", str(garbage)], f"{garbage}: not valid TOML"),
        (["solve", str(tmp_path / "dir.toml")], "not a config file"),
        (["solve", str(wrong)], "problem.x_mean: expected 12 numbers"),
        (["solve", "quadrotor", "--set", "problem.cov=-0.8"], "problem.cov: expected a finite number > 0"),
        (["solve", "quadrotor", "--set", "solver.lbfgs.steps=[]"], "solver.lbfgs.steps: expected a list of 1 to 64"),
        (["solve", "quadrotor", "--set", "solver.gamma=3"], "solver.gamma: moved to solver.proximal.gamma"),
        (
            ["solve", "quadrotor", "--set", "kernel.type=imq", "--set", 'features.type="neural"'],
            "features.file: expected a weights file",
        ),
        (["solve", "quadrotor", "--agents", "-5"], "problem.agents: expected an integer from 1"),
        (["coupled", "quadrotor", "--set", "problem.n=0"], "problem.n: expected an integer from 1"),
        (["reuse", str(tmp_path), "--agents", "4"], "not a run directory"),
    ]


def test_named_refusals_in_process(tmp_path):
    for i, (args, fragment) in enumerate(_named_cases(tmp_path)):
        out = tmp_path / f"out{i}"
        rc, err, stdout = cli_in_process([*args, "--out", str(out)])
        assert_one_line_refusal(rc, err, fragment)
        assert stdout == "" and not out.exists() and not list(tmp_path.glob(f".out{i}*")), args


@pytest.mark.parametrize("case", [0, 4])  # a broken TOML file, a bad --set value
def test_real_cli_subprocess_refuses_the_same_way(tmp_path, case):
    args, fragment = _named_cases(tmp_path)[case]
    out = tmp_path / "out"
    res = mfcx(*args, "--out", str(out), timeout=120)
    assert_one_line_refusal(res.returncode, res.stderr, fragment)
    assert not out.exists() and not list(tmp_path.glob(".out*")), args
