"""Generated invalid configs and argument lists thrown at the CLI: every one ends with exit status 2 and one
line, before any work: no traceback, no output directory, JAX never configured.

The generated cases call ``mfcx.cli.main`` in this process (hundreds of subprocesses would each start JAX);
a handful of the same kinds run as real subprocesses at the end.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from unittest import mock

import jax
import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mfcx import cli
from mfcx._config import NAME_PATTERN, SECTIONS, apply_overrides, from_dict, load_toml
from mfcx._presets import PRESETS

DYNAMICS = ("double-integrator", "quadrotor")
STATE_DIM = {"double-integrator": 6, "quadrotor": 12}
SETTINGS = {"deadline": None, "database": None, "suppress_health_check": [HealthCheck.too_slow]}
N_TOML, N_SET, N_ARGS, N_REUSE = 250, 200, 80, 40  # 570 generated cases in all

# ---------------------------------------------------------------- invalid values, key by key

POSITIVE = ["problem.mass", "problem.T", "problem.sharpness", "problem.cov", "kernel.sigma", "kernel.c"]
POSITIVE += ["kernel.beta", "solver.gd_learning_rate", "solver.gamma", "solver.tol"]
NONNEGATIVE = ["problem.gravity", "problem.alpha3", "kernel.alpha1"]
INTS = {
    "problem.n": (1, 100_000),
    "problem.agents": (1, 100_000_000),
    "problem.seed": (0, 2**31 - 1),
    "features.r": (2, 100_000),
    "features.seed": (0, 2**31 - 1),
    "solver.memory": (1, 1000),
    "solver.max_outer": (1, 10_000_000),
    "solver.chunk": (1, 10_000_000),
    "solver.iterations": (0, 1_000_000),
    "solver.gd_iterations": (0, 10_000_000),
}
CHOICES = {
    "problem.dynamics": ("double-integrator", "quadrotor"),
    "problem.scheme": ("euler", "rk4"),
    "problem.obstacles": ("none", "paper", "offset", "smooth"),
    "kernel.type": ("gaussian", "imq"),
    "features.type": ("neural", "rff"),
    "solver.precision": ("float32", "float64"),
}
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


def _bad_field():
    """(section, key, value): one field with a value its schema refuses, whatever the other fields are."""
    cases = [st.tuples(st.just(k), st.one_of(st.floats(max_value=0.0), NON_FINITE, NOT_A_NUMBER)) for k in POSITIVE]
    cases += [st.tuples(st.just(k), st.one_of(TINY_NEG, NON_FINITE, NOT_A_NUMBER)) for k in NONNEGATIVE]
    cases += [st.tuples(st.just(k), _int_bad(*r)) for k, r in INTS.items()]
    cases += [
        st.tuples(st.just(k), st.one_of(st.text(max_size=12).filter(lambda s, o=opts: s not in o), st.integers()))
        for k, opts in CHOICES.items()
    ]
    cases += [st.tuples(st.sampled_from(["problem.x_mean", "problem.target"]), _vector_bad())]
    cases += [
        st.tuples(
            st.just("solver.steps"),
            st.one_of(
                st.just([]),
                st.lists(st.floats(0.01, 1), min_size=0, max_size=4).map(lambda xs: [*xs, -0.5]),
                st.lists(st.floats(0.01, 1), min_size=65, max_size=70),
                st.just([1.0, math.nan]),
                st.floats(0.1, 1),
            ),
        )
    ]
    cases += [st.tuples(st.just("features.centred"), st.one_of(st.integers(), st.text(max_size=4), st.floats()))]
    cases += [st.tuples(st.just("features.file"), st.one_of(st.integers(), st.lists(st.text(max_size=2), max_size=2)))]
    cases += [st.tuples(st.just("features.file"), st.text(max_size=5).map(lambda s: s + "\0"))]
    return st.one_of(*cases).map(lambda kv: (*kv[0].split("."), kv[1]))


def _unknown_key():
    section = st.sampled_from(list(SECTIONS))
    return section.flatmap(
        lambda s: st.tuples(
            st.just(s),
            st.from_regex(r"[a-z_][a-z0-9_]{0,10}", fullmatch=True).filter(
                lambda k, s=s: k not in {f.name for f in SECTIONS[s].__dataclass_fields__.values()}
            ),
            st.integers(0, 5),
        )
    )


INCONSISTENT = st.one_of(
    st.just({"kernel": {"type": "imq"}, "features": {"type": "rff", "r": 10}}),
    st.just({"kernel": {"type": "imq"}}),  # the shipped neural weights fit the Gaussian kernel only
    st.floats(0.01, 100).filter(lambda x: x != 1.0).map(lambda s: {"kernel": {"sigma": s}}),
    st.floats(1e-3, 1e8).map(lambda a: {"problem": {"obstacles": "none", "alpha2": a}}),
    st.just({"solver": {"iterations": 0, "gd_iterations": 0}}),
    st.integers(1, 500).map(lambda k: {"features": {"type": "rff", "r": 2 * k + 1}}),
    st.sampled_from(DYNAMICS).map(lambda d: {"problem": {"dynamics": d, "x_mean": [0.0] * (18 - STATE_DIM[d])}}),
)
VALID_EXTRA = st.dictionaries(
    st.sampled_from(["agents", "seed", "n"]), st.integers(1, 9), max_size=2
)  # harmless valid keys beside the bad one


def _bad_name():
    return st.one_of(st.text(max_size=12).filter(lambda s: not NAME_PATTERN.fullmatch(s)), st.integers(), st.booleans())


def _merge(base: dict, extra: dict) -> dict:
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in base.items()}
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = out[k] | v
        else:
            out[k] = v
    return out


@st.composite
def invalid_config(draw) -> dict:
    """A config dict with exactly one kind of defect, on a valid base."""
    base: dict = {}
    preset = draw(st.sampled_from([None, "quadrotor"]))
    if preset:
        base["preset"] = preset
    if extra := draw(VALID_EXTRA):
        base["problem"] = extra
    kind = draw(st.sampled_from(["field", "field", "field", "unknown", "top", "section", "cross", "name", "preset"]))
    if kind == "field":
        section, key, value = draw(_bad_field())
        return _merge(base, {section: {key: value}})
    if kind == "unknown":
        section, key, value = draw(_unknown_key())
        return _merge(base, {section: {key: value}})
    if kind == "top":
        key = draw(
            st.from_regex(r"[a-z][a-z0-9_]{0,8}", fullmatch=True).filter(
                lambda k: k not in (*SECTIONS, "name", "preset")
            )
        )
        return base | {key: draw(st.integers() | st.text(max_size=4) | st.just({"a": 1}))}
    if kind == "section":
        return base | {
            draw(st.sampled_from(list(SECTIONS))): draw(
                st.integers() | st.text(max_size=4) | st.lists(st.integers(), max_size=2)
            )
        }
    if kind == "cross":
        return _merge(base, draw(INCONSISTENT))
    if kind == "name":
        return base | {"name": draw(_bad_name())}
    return base | {
        "preset": draw(
            st.text(max_size=10).filter(lambda s: s not in PRESETS)
            | st.integers()
            | st.lists(st.integers(), max_size=2)
        )
    }


def _toml_text(cfg: dict) -> str:
    """TOML for ``cfg`` (values TOML cannot hold as typed, e.g. a NUL, are simply what TOML makes of them)."""
    return tomli_w.dumps(cfg)


def _literal(value: object) -> str:
    """``value`` as one inline TOML value, as a user would type it after ``--set key=``."""
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {_literal(v)}" for k, v in value.items()) + "}"
    if isinstance(value, list):
        return "[" + ", ".join(_literal(v) for v in value) + "]"
    return tomli_w.dumps({"v": value}).split("=", 1)[1].strip()


# ---------------------------------------------------------------- running one case


def _run_cli(argv: list[str]) -> tuple[int, str, str]:
    err, out = io.StringIO(), io.StringIO()
    with (
        mock.patch.object(cli, "configure_jax", side_effect=AssertionError("configure_jax reached")),
        contextlib.redirect_stderr(err),
        contextlib.redirect_stdout(out),
    ):
        rc = cli.main(argv)
    return rc, err.getvalue(), out.getvalue()


def _assert_refused(argv: list[str], tmp: Path, allowed: set[str]) -> str:
    out = tmp / "out"
    rc, err, stdout = _run_cli(
        [*argv, "--out", str(out)] if argv and argv[0] in ("solve", "reuse", "coupled") else argv
    )
    assert rc == 2, (argv, rc, err)
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("mfcx: error: "), (argv, err)
    assert "Traceback" not in err and stdout == "", (argv, err, stdout)
    assert not out.exists(), argv
    assert {p.name for p in tmp.iterdir()} <= allowed, (argv, sorted(p.name for p in tmp.iterdir()))
    assert jax.config.jax_enable_x64, "the process's float64 setting was changed"
    return lines[0]


def _tmp():
    return tempfile.TemporaryDirectory(prefix="mfcx-fuzz-")


# ---------------------------------------------------------------- the generated cases


def test_generated_invalid_toml_configs():
    seen = []

    @settings(max_examples=N_TOML, **SETTINGS)
    @given(cfg=invalid_config(), broken=st.sampled_from([None, None, None, None, "syntax", "binary", "dir", "missing"]))
    def check(cfg, broken):
        seen.append(1)
        with _tmp() as d:
            tmp = Path(d)
            path = tmp / "cfg.toml"
            if broken is None:
                path.write_text(_toml_text(cfg))
            elif broken == "syntax":
                path.write_text(_toml_text(cfg) + "\n[problem\nagents = \n")
            elif broken == "binary":
                path.write_bytes(b"\xff\xfe\x00garbage" + _toml_text(cfg).encode())
            elif broken == "dir":
                path.mkdir()
            msg = _assert_refused(["solve", str(path), "--quiet"], tmp, {"cfg.toml"})
            if broken in ("syntax", "binary"):
                assert "not valid TOML" in msg, msg

    check()
    assert len(seen) >= N_TOML


def test_generated_invalid_set_overrides():
    seen = []

    def bad_items():
        field = _bad_field().map(lambda skv: [f"{skv[0]}.{skv[1]}={_literal(skv[2])}"])
        unknown = _unknown_key().map(lambda skv: [f"{skv[0]}.{skv[1]}={skv[2]}"])
        cross = INCONSISTENT.map(lambda d: [f"{s}.{k}={_literal(v)}" for s, kv in d.items() for k, v in kv.items()])
        malformed = st.one_of(
            st.text(max_size=12).filter(lambda s: "=" not in s and not s.startswith("-")),
            st.from_regex(r"[a-z]{1,8}(\.[a-z]{1,8}){0,3}", fullmatch=True)
            .filter(lambda k: k.split(".")[0] not in SECTIONS and k != "name")
            .map(lambda k: f"{k}=1"),
            st.sampled_from(list(SECTIONS)).map(lambda s: f"{s}=1"),
            st.sampled_from(["solver.tol=abc", "problem.n=[1,2", "problem.x_mean=nan", "solver.tol=0.5\nsolver.x=1"]),
            _bad_name().map(lambda n: f"name={_literal(n)}"),
        ).map(lambda s: [s])
        valid = st.lists(st.sampled_from(["problem.agents=5", "solver.tol=0.3", "problem.n=8"]), max_size=2)
        return st.tuples(valid, st.one_of(field, unknown, cross, malformed)).map(
            lambda t: t[0] + t[1]
        )  # bad last: it wins

    @settings(max_examples=N_SET, **SETTINGS)
    @given(
        items=bad_items(),
        base=st.sampled_from(["quadrotor", "double-integrator"]),
        cmd=st.sampled_from(["solve", "solve", "coupled"]),
    )
    def check(items, base, cmd):
        seen.append(1)
        argv = [cmd, base, "--quiet"]
        for item in items:
            argv += ["--set", item]
        with _tmp() as d:
            _assert_refused(argv, Path(d), set())

    check()
    assert len(seen) >= N_SET


def test_generated_bad_arguments():
    seen = []
    bad = st.one_of(
        st.tuples(st.sampled_from(["solve", "coupled"]), st.just("--agents"), st.integers(max_value=0).map(str)),
        st.tuples(
            st.sampled_from(["solve", "coupled"]), st.just("--agents"), st.sampled_from(["x", "1.5", "1e3", "", "two"])
        ),
        st.tuples(st.sampled_from(["solve", "coupled"]), st.just("--seed"), st.integers(max_value=-1).map(str)),
        st.tuples(st.sampled_from(["solve", "coupled"]), st.just("--seed"), st.integers(min_value=2**31).map(str)),
        st.tuples(
            st.just("coupled"),
            st.just("--form"),
            st.text(max_size=6).filter(lambda s: s not in ("exact", "expanded") and not s.startswith("-")),
        ),
        st.tuples(
            st.sampled_from(["solve", "coupled"]),
            st.sampled_from(["--bogus", "--agent-count", "--frobnicate"]),
            st.just("1"),
        ),
    )

    @settings(max_examples=N_ARGS, **SETTINGS)
    @given(case=bad, preset=st.sampled_from([*PRESETS, "nope-preset"]))
    def check(case, preset):
        seen.append(1)
        cmd, flag, value = case
        with _tmp() as d:
            _assert_refused([cmd, preset, "--quiet", flag, value], Path(d), set())

    check()
    assert len(seen) >= N_ARGS
    for argv in (["frobnicate"], [], ["solve"], ["reuse"], ["solve", "nope-preset"], ["experiment", "nope"]):
        with _tmp() as d:
            _assert_refused(argv, Path(d), set())


def test_generated_bad_run_dirs_for_reuse():
    seen = []

    @settings(max_examples=N_REUSE, **SETTINGS)
    @given(
        kind=st.sampled_from(["missing", "file", "empty", "config-dir", "config"]),
        cfg=invalid_config(),
        agents=st.sampled_from(["4", "0", "-3"]),
    )
    def check(kind, cfg, agents):
        seen.append(1)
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
                (run / "config.toml").write_text(_toml_text(cfg))
            _assert_refused(["reuse", str(run), "--agents", agents, "--quiet"], tmp, {"run"})

    check()
    assert len(seen) >= N_REUSE


def test_total_generated_cases():
    assert N_TOML + N_SET + N_ARGS + N_REUSE >= 500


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
        ({"oops": {}}, "oops: unknown key (expected one of preset, name, problem, kernel, features, solver)"),
        ({"problem": 3}, "problem: expected a table"),
        ({"name": "../../etc"}, "name: expected 1 to 100 letters"),
        ({"kernel": {"type": "imq"}, "features": {"type": "rff"}}, 'needs kernel.type = "gaussian"'),
        ({"problem": {"alpha2": 5.0}}, 'problem.alpha2: expected 0 with problem.obstacles = "none"'),
        ({"solver": {"iterations": 0}}, "solver.iterations: expected at least one primal iteration"),
        ({"solver": {"steps": []}}, "solver.steps: expected a list of 1 to 64 positive"),
        ({"features": {"centred": 1}}, "features.centred: expected true or false, got 1"),
        ({"preset": 3}, "preset: expected a preset name"),
    ],
)
def test_schema_messages(data, fragment):
    with pytest.raises(ValueError) as info:
        from_dict(data, PRESETS["quadrotor"])
    assert fragment in str(info.value) and "\n" not in str(info.value), str(info.value)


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


# ---------------------------------------------------------------- the real command line, a handful of cases

ENV = {**os.environ, "MFCX_COMPILATION_CACHE": "off", "JAX_PLATFORMS": "cpu"}


def test_real_cli_subprocesses_refuse_the_same_way(tmp_path):
    syntax = tmp_path / "syntax.toml"
    syntax.write_text('preset = "quadrotor"\n[problem\nagents = 3\n')
    garbage = tmp_path / "garbage.toml"
    garbage.write_bytes(bytes(range(256)) * 8)
    (tmp_path / "dir.toml").mkdir()
    wrong = tmp_path / "wrong.toml"
    wrong.write_text(_toml_text({"problem": {"x_mean": [0.0, 1.0]}}))
    cases = [
        (["solve", str(syntax)], "not valid TOML"),
        (["solve", str(garbage)], "not valid TOML"),
        (["solve", str(tmp_path / "dir.toml")], "not a config file"),
        (["solve", str(wrong)], "problem.x_mean: expected 12 numbers"),
        (["solve", "quadrotor", "--set", "problem.cov=-0.8"], "problem.cov"),
        (["solve", "quadrotor", "--set", "solver.steps=[]"], "solver.steps"),
        (["solve", "quadrotor", "--set", "kernel.type=imq"], "features.file"),
        (["solve", "quadrotor", "--agents", "-5"], "problem.agents"),
        (["coupled", "quadrotor", "--set", "problem.n=0"], "problem.n"),
        (["reuse", str(tmp_path), "--agents", "4"], "not a run directory"),
    ]
    for i, (args, fragment) in enumerate(cases):
        out = tmp_path / f"out{i}"
        res = subprocess.run(
            [sys.executable, "-m", "mfcx.cli", *args, "--out", str(out)],
            capture_output=True,
            text=True,
            env=ENV,
            timeout=120,
        )
        lines = res.stderr.strip().splitlines()
        assert res.returncode == 2 and len(lines) == 1 and "Traceback" not in res.stderr, (args, res.stderr)
        assert lines[0].startswith("mfcx: error: ") and fragment in lines[0], (args, lines[0])
        assert not out.exists() and not list(tmp_path.glob(f".out{i}*")), args
