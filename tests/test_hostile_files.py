"""Hostile files in a run directory: every damaged, unsafe, oversized or foreign file is refused, by the loaders
with a ValueError that says what is wrong, and by ``mfcx reuse`` with exit status 2, one line and no output.

One small real run is solved once (a subprocess, as the user would); each case copies it and damages one file.
``mfcx reuse`` runs in this process for every case (``mfcx.cli.main``), and as a real subprocess for one.
"""

from __future__ import annotations

import contextlib
import io
import json
import pickle
import shutil
import tracemalloc
import zipfile
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
import pytest

from helpers import assert_one_line_refusal, cli_in_process, mfcx
from mfcx import _io
from mfcx import _run_files as rd
from mfcx._pipeline import load_run


@pytest.fixture(scope="module")
def run(toy_quad_run) -> Path:
    return toy_quad_run


# ---------------------------------------------------------------- building damaged files


def _members(path: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as zf:
        return {i.filename: zf.read(i) for i in zf.infolist()}


def _zip(path: Path, members: dict[str, bytes], compression: int = zipfile.ZIP_STORED) -> None:
    with zipfile.ZipFile(path, "w", compression=compression) as zf:
        for name, data in members.items():
            zf.writestr(name, data)


def _npy(arr: np.ndarray, allow_pickle: bool = False) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.asanyarray(arr), allow_pickle=allow_pickle)
    return buf.getvalue()


def _array(members: dict[str, bytes], key: str) -> np.ndarray:
    return np.lib.format.read_array(io.BytesIO(members[f"{key}.npy"]), allow_pickle=False)


def _with_meta(path: Path, **changes: object) -> None:
    members = _members(path)
    meta = json.loads(str(_array(members, "__meta__")[()])) | changes
    members["__meta__.npy"] = _npy(np.array(json.dumps(meta)))
    _zip(path, members)


def _with_entry(path: Path, key: str, data: bytes) -> None:
    members = _members(path)
    members[f"{key}.npy"] = data
    _zip(path, members)


def _member_data_offset(path: Path, name: str) -> tuple[int, int]:
    """(offset in the file of the member's stored bytes, their length)."""
    raw = path.read_bytes()
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo(name)
    h = info.header_offset
    name_len = int.from_bytes(raw[h + 26 : h + 28], "little")
    extra_len = int.from_bytes(raw[h + 28 : h + 30], "little")
    return h + 30 + name_len + extra_len, info.compress_size


def _flip(path: Path, pos: int, bit: int = 2) -> None:
    data = bytearray(path.read_bytes())
    data[pos] ^= 1 << bit
    path.write_bytes(bytes(data))


class _Unpickled:
    """Unpickling this creates the file ``marker``: the proof that a load executed pickled code."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _oversized_header(shape: tuple[int, ...]) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": shape})
    return buf.getvalue() + np.zeros(16).tobytes()


def _zip_bomb(path: Path, key: str, nbytes: int) -> None:
    """Replace ``key`` by a deflated member of ``nbytes`` zeros (a few kB on disk)."""
    members = _members(path)
    members[f"{key}.npy"] = _npy(np.zeros((nbytes // 8 // 50, 50)))
    _zip(path, members, zipfile.ZIP_DEFLATED)


def _other_problem_dual(run: Path, dual: Path) -> None:
    """``dual.npz`` of another problem (the double integrator, same grid and features), a of the right shape."""
    from mfcx._presets import PRESETS, build_problem, with_agents

    a, features, K_r, _ = rd.load_dual(run / "dual.npz")
    cfg = with_agents(PRESETS["double-integrator"], 6)
    from dataclasses import replace

    cfg = replace(cfg, problem=replace(cfg.problem, n=a.shape[0]))
    rd.save_dual(dual, build_problem(cfg, features=features, K_r=K_r), a)


# Each case: name -> (file damaged, damage(path, run, tmp), the fragment the message must hold).
Damage = Callable[[Path, Path, Path], None]


def _truncate(fraction: float) -> Damage:
    def damage(p: Path, run: Path, tmp: Path) -> None:
        data = p.read_bytes()
        p.write_bytes(data[: int(len(data) * fraction)])

    return damage


def _bitflip_data(p: Path, run: Path, tmp: Path) -> None:
    off, size = _member_data_offset(p, "a.npy")
    _flip(p, off + size // 2)  # inside a's float data: the stored CRC-32 no longer matches


def _bitflip_header(p: Path, run: Path, tmp: Path) -> None:
    off, _ = _member_data_offset(p, "a.npy")
    raw = p.read_bytes()
    pos = raw.index(b"'shape': (", off) + len(b"'shape': (")
    data = bytearray(raw)
    data[pos] = ord("9")  # the .npy header now declares another number of rows
    p.write_bytes(bytes(data))


def _bitflip_directory(p: Path, run: Path, tmp: Path) -> None:
    raw = p.read_bytes()
    cd = raw.rindex(b"PK\x01\x02")  # the central-directory record of the last member
    _flip(p, cd + 16)  # its CRC-32


def _bitflip_directory_name(p: Path, run: Path, tmp: Path) -> None:
    raw = p.read_bytes()
    cd = raw.index(b"PK\x01\x02")
    _flip(p, cd + 46, bit=0)  # first letter of the first member's name in the central directory


def _pickled_entry(p: Path, run: Path, tmp: Path) -> None:
    marker = str(tmp / "pwned")
    _with_entry(p, "a", _npy(np.array([_Unpickled(marker), None], dtype=object), allow_pickle=True))


def _pickled_npz(p: Path, run: Path, tmp: Path) -> None:
    members = _members(p)
    arrays = {name[: -len(".npy")]: _array(members, name[: -len(".npy")]) for name in members}
    arrays["a"] = np.array([_Unpickled(str(tmp / "pwned"))], dtype=object)
    with p.open("wb") as fh:
        np.savez(fh, allow_pickle=True, **arrays)


def _raw_pickle(p: Path, run: Path, tmp: Path) -> None:
    import pickle

    p.write_bytes(pickle.dumps({"a": _Unpickled(str(tmp / "pwned"))}))


def _pickled_npy_file(p: Path, run: Path, tmp: Path) -> None:
    p.write_bytes(_npy(np.array([_Unpickled(str(tmp / "pwned"))], dtype=object), allow_pickle=True))


def _nan_in_a(p: Path, run: Path, tmp: Path) -> None:
    a = _array(_members(p), "a").copy()
    a[3, 7] = np.nan
    _with_entry(p, "a", _npy(a))


def _complex_a(p: Path, run: Path, tmp: Path) -> None:
    _with_entry(p, "a", _npy(_array(_members(p), "a").astype(np.complex128)))


def _string_a(p: Path, run: Path, tmp: Path) -> None:
    _with_entry(p, "a", _npy(_array(_members(p), "a").astype(str)))


def _symlink_to(target: str) -> Damage:
    def damage(p: Path, run: Path, tmp: Path) -> None:
        p.unlink()
        p.symlink_to(target)

    return damage


def _not_npy_member(p: Path, run: Path, tmp: Path) -> None:
    members = _members(p)
    members["payload.py"] = b"import os; os.system('touch pwned')\n"
    _zip(p, members)


def _swap_format(p: Path, run: Path, tmp: Path) -> None:
    other = "solution.npz" if p.name == "dual.npz" else "dual.npz"
    shutil.copyfile(run / other, p)


CASES: dict[str, tuple[str, Damage, str]] = {
    "truncated-half": ("dual.npz", _truncate(0.5), "corrupted or truncated"),
    "truncated-10-bytes": ("dual.npz", lambda p, r, t: p.write_bytes(p.read_bytes()[:10]), "corrupted or truncated"),
    "empty": ("dual.npz", _truncate(0.0), "corrupted or truncated"),
    "bit-flip-data": ("dual.npz", _bitflip_data, "Bad CRC-32"),
    "bit-flip-npy-header": ("dual.npz", _bitflip_header, "corrupted"),
    "bit-flip-directory-crc": ("dual.npz", _bitflip_directory, "Bad CRC-32"),
    "bit-flip-directory-name": ("dual.npz", _bitflip_directory_name, "dual.npz: "),
    "pickled-entry": ("dual.npz", _pickled_entry, "object array (pickled"),
    "pickled-npz": ("dual.npz", _pickled_npz, "object array (pickled"),
    "raw-pickle": ("dual.npz", _raw_pickle, "corrupted or truncated"),
    "pickled-npy-file": ("dual.npz", _pickled_npy_file, "a plain .npy array"),
    "not-a-zip": ("dual.npz", lambda p, r, t: p.write_text("just some text\n" * 20), "not a zip file"),
    "newer-version": ("dual.npz", lambda p, r, t: _with_meta(p, version=2), "newer mfcx"),
    "version-as-string": ("dual.npz", lambda p, r, t: _with_meta(p, version="1"), "expected format version 1"),
    "wrong-format": ("dual.npz", _swap_format, "expected format 'mfcx.dual', got 'mfcx.solution'"),
    "no-fingerprint": ("dual.npz", lambda p, r, t: _with_meta(p, fingerprint=None), "no problem fingerprint"),
    "nan-metadata": ("dual.npz", lambda p, r, t: _with_meta(p, n=float("nan")), "non-finite number NaN"),
    "oversized-shape": ("dual.npz", lambda p, r, t: _with_entry(p, "a", _oversized_header((10**9, 50))), "oversized"),
    "shape-beyond-data": ("dual.npz", lambda p, r, t: _with_entry(p, "a", _oversized_header((8, 50))), "holds 128"),
    "nan-in-a": ("dual.npz", _nan_in_a, "entry 'a': non-finite"),
    "complex-a": ("dual.npz", _complex_a, "dtype complex128 is not allowed"),
    "string-a": ("dual.npz", _string_a, "is not allowed"),
    "extra-member": ("dual.npz", _not_npy_member, "unexpected archive member 'payload.py'"),
    "symlink-dev-zero": ("dual.npz", _symlink_to("/dev/zero"), "dual.npz"),
    "symlink-dangling": ("dual.npz", _symlink_to("/nonexistent/dual.npz"), "dual.npz"),
    "other-problem": ("dual.npz", lambda p, r, t: _other_problem_dual(r, p), "another problem"),
    "config-edited": (
        "config.toml",
        lambda p, r, t: p.write_text(p.read_text().replace("alpha3 = 2000.0", "alpha3 = 2500.0")),
        "another problem",
    ),
    "config-other-n": (
        "config.toml",
        lambda p, r, t: p.write_text(p.read_text().replace("n = 8\n", "n = 9\n")),
        "another problem",
    ),
    "config-garbage": ("config.toml", lambda p, r, t: p.write_bytes(bytes(range(256)) * 4), "not valid TOML"),
}
SOLUTION_CASES = [
    "truncated-half",
    "empty",
    "bit-flip-data",
    "bit-flip-directory-crc",
    "pickled-entry",
    "pickled-npy-file",
    "newer-version",
    "wrong-format",
    "oversized-shape",
    "nan-in-a",
    "complex-a",
    "no-fingerprint",
]


def _damaged(run: Path, tmp: Path, case: str, file: str | None = None) -> Path:
    target, damage, _ = CASES[case]
    bad = tmp / f"run-{case}"
    shutil.copytree(run, bad, symlinks=True, ignore=shutil.ignore_patterns("figures"))  # the figures play no part
    damage(bad / (file or target), run, tmp)
    return bad


# ---------------------------------------------------------------- the loaders


def test_undamaged_run_loads(run):
    a, features, _, meta = rd.load_dual(run / "dual.npz")
    assert a.shape == (8, features.r) and meta["version"] == 1 and meta["format"] == rd.DUAL_FORMAT
    arrays, smeta = rd.load_solution(run / "solution.npz")
    assert arrays["states"].shape == (6, 9, 12) and smeta["fingerprint"] == meta["fingerprint"]
    _, problem, a2, _ = load_run(run)
    assert problem.fingerprint() == meta["fingerprint"]
    np.testing.assert_array_equal(a, a2)
    assert _io.entry_names(run / "dual.npz") >= {"a", "K_r", "features.landmarks", "features.W"}  # default: Nystrom


@pytest.mark.parametrize("case", [c for c, (f, _, _) in CASES.items() if f == "dual.npz"])
def test_load_dual_refuses(run, tmp_path, case):
    bad = _damaged(run, tmp_path, case)
    fragment = CASES[case][2]
    loader = load_run if fragment == "another problem" else (lambda d: rd.load_dual(d / "dual.npz"))
    with pytest.raises(ValueError) as info:
        loader(bad)
    msg = str(info.value)
    assert fragment in msg, msg
    assert "\n" not in msg and str(bad / "dual.npz") in msg, msg
    assert not (tmp_path / "pwned").exists()


@pytest.mark.parametrize("case", SOLUTION_CASES)
def test_load_solution_refuses(run, tmp_path, case):
    bad = _damaged(run, tmp_path, case, "solution.npz")
    fragment = CASES[case][2].replace("'mfcx.dual', got 'mfcx.solution'", "'mfcx.solution', got 'mfcx.dual'")
    with pytest.raises(ValueError) as info:
        rd.load_solution(bad / "solution.npz")
    msg = str(info.value)
    assert fragment in msg and "\n" not in msg and str(bad / "solution.npz") in msg, msg
    assert not (tmp_path / "pwned").exists()


@pytest.mark.parametrize("case", ["config-edited", "config-other-n", "config-garbage"])
def test_load_run_refuses_config(run, tmp_path, case):
    bad = _damaged(run, tmp_path, case)
    with pytest.raises(ValueError, match=CASES[case][2]):
        load_run(bad)


def test_pickle_payload_would_run_code_but_is_never_executed(run, tmp_path):
    # the payload would run code in a careless reader: its opcodes call open() (read here without executing) ...
    import pickletools

    ops = [(op.name, arg) for op, arg, _ in pickletools.genops(pickle.dumps(_Unpickled(str(tmp_path / "proof"))))]
    names = [arg for name, arg in ops if name in ("SHORT_BINUNICODE", "BINUNICODE", "UNICODE")]
    assert "open" in names and ("STACK_GLOBAL", None) in ops and ("REDUCE", None) in ops  # io.open(marker, "w")
    # ... and never through mfcx: not from the loaders, not from the low-level reader
    for case in ("pickled-entry", "pickled-npz", "raw-pickle", "pickled-npy-file"):
        bad = _damaged(run, tmp_path, case)
        dual = bad / "dual.npz"
        for load, arg in ((rd.load_dual, dual), (load_run, bad), (rd.load_solution, dual)):
            with pytest.raises(ValueError):
                load(arg)
        with pytest.raises(ValueError):
            _io.read_npz(dual, rd.DUAL_FORMAT, {})
        with contextlib.suppress(ValueError):
            _io.entry_names(dual)  # reads the zip directory alone
        assert not (tmp_path / "pwned").exists(), case


def test_zip_bomb_is_refused_before_decompressing(run, tmp_path, monkeypatch):
    bad = _damaged(run, tmp_path, "truncated-half")  # any copy; dual.npz is replaced below
    shutil.copyfile(run / "dual.npz", bad / "dual.npz")
    _zip_bomb(bad / "dual.npz", "a", 64 * 1024**2)  # 64 MB of zeros in a few kB
    assert (bad / "dual.npz").stat().st_size < 1024**2
    monkeypatch.setenv("MFCX_MAX_ARRAY_BYTES", str(8 * 1024**2))
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match="oversized file: its arrays declare more than 8388608 bytes"):
            rd.load_dual(bad / "dual.npz")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 4 * 1024**2, peak
    # the cap is the caller's to set, too
    with pytest.raises(ValueError, match="oversized"):
        _io.read_npz(run / "dual.npz", rd.DUAL_FORMAT, {}, max_bytes=1000)
    monkeypatch.setenv("MFCX_MAX_ARRAY_BYTES", "lots")
    with pytest.raises(ValueError, match="MFCX_MAX_ARRAY_BYTES"):
        rd.load_dual(run / "dual.npz")


def test_huge_file_refused_without_reading(run, tmp_path, monkeypatch):
    monkeypatch.setattr(_io, "MAX_FILE_BYTES", 1000)
    with pytest.raises(ValueError, match="larger than 1000 bytes"):
        rd.load_dual(run / "dual.npz")


# ---------------------------------------------------------------- mfcx reuse, the command line

# refused only once the problem is built (its fingerprint against the stored one): JAX is configured first
AFTER_JAX = {case for case, (_, _, fragment) in CASES.items() if fragment == "another problem"}


def _assert_refused(rc: object, stderr: str, fragment: str, dest: Path) -> None:
    assert_one_line_refusal(rc, stderr, fragment)
    assert not dest.exists(), dest
    assert not [p for p in dest.parent.iterdir() if p.name.startswith(f".{dest.name}")], list(dest.parent.iterdir())


def _reuse_in_process(bad: Path, dest: Path, case: str) -> None:
    """``mfcx reuse BAD`` through ``mfcx.cli.main`` here: refused before JAX is configured, except the cases that
    need the problem built (configure_jax is then skipped, so this process keeps float64); never solved."""
    rc, err, out = cli_in_process(
        ["reuse", str(bad), "--agents", "4", "--out", str(dest), "--quiet"],
        jax="allow" if case in AFTER_JAX else "refuse",
    )
    _assert_refused(rc, err, CASES[case][2], dest)
    assert out == "" and jax.config.jax_enable_x64


def test_reuse_refuses_every_damaged_run(run, tmp_path):
    assert AFTER_JAX == {"other-problem", "config-edited", "config-other-n"}
    for case in CASES:
        bad = _damaged(run, tmp_path, case)
        (tmp_path / f"out-{case}").mkdir()
        _reuse_in_process(bad, tmp_path / f"out-{case}" / "reuse", case)
    assert not (tmp_path / "pwned").exists()


def test_reuse_subprocess_refuses(run, tmp_path):
    """The real command line, once: a pickle payload is refused with exit status 2, one line, and never runs."""
    bad = _damaged(run, tmp_path, "pickled-entry")
    dest = tmp_path / "outs" / "reuse"
    dest.parent.mkdir()
    res = mfcx("reuse", str(bad), "--agents", "4", "--out", str(dest))
    _assert_refused(res.returncode, res.stderr, CASES["pickled-entry"][2], dest)
    assert not (tmp_path / "pwned").exists()


def test_reuse_refuses_zip_bomb(run, tmp_path, monkeypatch):
    bad = _damaged(run, tmp_path, "truncated-half")
    shutil.copyfile(run / "dual.npz", bad / "dual.npz")
    _zip_bomb(bad / "dual.npz", "a", 64 * 1024**2)
    dest = tmp_path / "outs" / "reuse"
    dest.parent.mkdir()
    monkeypatch.setenv("MFCX_MAX_ARRAY_BYTES", "8e6")  # read when the file is, as from a user's environment
    rc, err, _ = cli_in_process(["reuse", str(bad), "--agents", "4", "--out", str(dest), "--quiet"])
    _assert_refused(rc, err, "oversized file", dest)
    assert "8000000" in err  # the cap set in the environment, not the default
