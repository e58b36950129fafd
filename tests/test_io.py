"""Pickle-free .npz files: round trip, and every damaged or unsafe file refused with a clear ValueError."""

from __future__ import annotations

import json
import os
import pickle
import re
import zipfile

import numpy as np
import pytest

from mfcx import _io

FMT = "mfcx.test-format"
SCHEMA = {
    "w": (("n", 3), "f"),
    "b": (("n",), "f"),
    "idx": ((None,), "i"),
    "mask": ((2, 2), "b"),
}


def _arrays(seed=0):
    rng = np.random.default_rng(seed)
    return {
        "w": rng.normal(size=(5, 3)),
        "b": rng.normal(size=5),
        "idx": np.arange(7, dtype=np.int64),
        "mask": np.array([[True, False], [False, True]]),
    }


def _write(path, arrays=None, meta=None):
    _io.write_npz(
        path, _arrays() if arrays is None else arrays, {"format": FMT, "version": 1} if meta is None else meta
    )
    return path


# ---------------------------------------------------------------- round trip


def test_round_trip(tmp_path):
    arrays = _arrays()
    meta = {"format": FMT, "version": 1, "note": "hello", "nested": {"a": [1, 2.5]}}
    path = tmp_path / "sub" / "f.npz"  # parent folder created
    _io.write_npz(path, arrays, meta)
    back, m = _io.read_npz(path, FMT, SCHEMA)
    assert set(back) == set(arrays)
    for k in arrays:
        np.testing.assert_array_equal(back[k], arrays[k])
        assert back[k].dtype == arrays[k].dtype
    assert m["note"] == "hello" and m["nested"] == {"a": [1, 2.5]} and m["version"] == 1
    assert m["sizes"] == {"n": 5}
    # atomic write: no temporary files left beside it
    assert sorted(os.listdir(path.parent)) == ["f.npz"]
    # the file is a plain zip of .npy members, none of them pickled
    with zipfile.ZipFile(path) as zf:
        assert sorted(zf.namelist()) == sorted(f"{k}.npy" for k in [*arrays, _io.META_KEY])
        for name in zf.namelist():
            with zf.open(name) as fh:
                np.lib.format.read_array(fh, allow_pickle=False)  # raises on any pickled member


def test_overwrite_replaces_content(tmp_path):
    path = tmp_path / "f.npz"
    _write(path, _arrays(0))
    _write(path, _arrays(1))
    back, _ = _io.read_npz(path, FMT, SCHEMA)
    np.testing.assert_array_equal(back["w"], _arrays(1)["w"])


def test_versions_and_finite_options(tmp_path):
    path = _write(tmp_path / "f.npz", meta={"format": FMT, "version": 3})
    _io.read_npz(path, FMT, SCHEMA, versions=(1, 3))
    arr = _arrays()
    arr["w"][0, 0] = np.nan
    p2 = _write(tmp_path / "g.npz", arr)
    back, _ = _io.read_npz(p2, FMT, SCHEMA, require_finite=False)
    assert np.isnan(back["w"][0, 0])


def test_integers_accepted_where_floats_expected(tmp_path):
    arr = _arrays()
    arr["b"] = np.arange(5)
    back, _ = _io.read_npz(_write(tmp_path / "f.npz", arr), FMT, SCHEMA)
    np.testing.assert_array_equal(back["b"], np.arange(5))


def test_write_refuses_object_arrays_and_bad_meta(tmp_path):
    with pytest.raises(ValueError, match="object"):
        _io.write_npz(tmp_path / "f.npz", {"w": np.array([{"a": 1}], dtype=object)}, {"format": FMT, "version": 1})
    with pytest.raises(ValueError, match="format"):
        _io.write_npz(tmp_path / "f.npz", {"w": np.zeros(3)}, {"version": 1})
    with pytest.raises(ValueError, match="version"):
        _io.write_npz(tmp_path / "f.npz", {"w": np.zeros(3)}, {"format": FMT})
    assert not (tmp_path / "f.npz").exists()
    assert os.listdir(tmp_path) == []


def test_write_json(tmp_path):
    path = tmp_path / "a.json"
    _io.write_json(path, {"x": [1, 2], "y": "z"})
    assert json.loads(path.read_text()) == {"x": [1, 2], "y": "z"}
    with pytest.raises(ValueError):
        _io.write_json(tmp_path / "b.json", {"x": float("nan")})
    assert not (tmp_path / "b.json").exists()


# ---------------------------------------------------------------- refused files


def _read(path):
    return _io.read_npz(path, FMT, SCHEMA)


def test_missing_file(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        _read(tmp_path / "nope.npz")


@pytest.mark.parametrize("fraction", [0.0, 0.1, 0.5, 0.9, 0.99])
def test_truncated_file(tmp_path, fraction):
    path = _write(tmp_path / "f.npz")
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])
    with pytest.raises(ValueError, match=re.escape(str(path))):
        _read(path)


def _flip_bit_in(path, needle: bytes, bit=3):
    data = bytearray(path.read_bytes())
    pos = data.find(needle)
    assert pos >= 0
    data[pos + len(needle) // 2] ^= 1 << bit
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("entry", ["w", "b", "idx", "meta"])
def test_bit_flipped_file(tmp_path, entry):
    arrays = _arrays()
    path = _write(tmp_path / "f.npz", arrays)
    if entry == "meta":
        needle = FMT.encode("utf-32-le")  # 0-d unicode arrays are stored as UCS-4
    else:
        needle = np.ascontiguousarray(arrays[entry]).tobytes()
    _flip_bit_in(path, needle)
    with pytest.raises(ValueError, match=re.escape(str(path))):
        _read(path)


def test_bit_flip_in_zip_directory(tmp_path):
    path = _write(tmp_path / "f.npz")
    data = bytearray(path.read_bytes())
    pos = data.rfind(b"PK\x05\x06")  # end-of-central-directory record
    data[pos + 1] ^= 0x10
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=re.escape(str(path))):
        _read(path)


def test_pickled_object_array_in_npz(tmp_path):
    path = tmp_path / "evil.npz"
    meta = np.array(json.dumps({"format": FMT, "version": 1}))
    np.savez(path, __meta__=meta, w=np.array([{"a": 1}, None], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match=r"unsafe|pickle|object"):
        _read(path)


def test_pickled_object_array_npy_renamed(tmp_path):
    path = tmp_path / "evil.npy"
    np.save(path, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    renamed = tmp_path / "evil.npz"
    path.rename(renamed)
    with pytest.raises(ValueError, match=re.escape(str(renamed))):
        _read(renamed)


def test_raw_pickle_file(tmp_path):
    path = tmp_path / "evil.npz"
    path.write_bytes(pickle.dumps({"w": np.zeros((5, 3))}))
    with pytest.raises(ValueError, match=re.escape(str(path))):
        _read(path)


@pytest.mark.parametrize("content", [b"hello world\n", b"", b"PK\x03\x04garbage", b"\x93NUMPY garbage"])
def test_non_npz_bytes(tmp_path, content):
    path = tmp_path / "f.npz"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=re.escape(str(path))):
        _read(path)


def test_plain_npy_file_is_refused_with_valueerror(tmp_path):
    # a valid, pickle-free .npy (not an archive) under an .npz name: np.load returns an ndarray, not an NpzFile
    path = tmp_path / "plain.npy"
    np.save(path, np.zeros((5, 3)))
    renamed = tmp_path / "plain.npz"
    path.rename(renamed)
    with pytest.raises(ValueError, match=re.escape(str(renamed))):
        _read(renamed)


def test_npz_without_metadata(tmp_path):
    path = tmp_path / "f.npz"
    np.savez(path, **_arrays())
    with pytest.raises(ValueError, match="metadata"):
        _read(path)


@pytest.mark.parametrize("meta", ['["not", "a", "dict"]', "{not json", '"just a string"'])
def test_bad_metadata_json(tmp_path, meta):
    path = tmp_path / "f.npz"
    np.savez(path, __meta__=np.array(meta), **_arrays())
    with pytest.raises(ValueError, match=re.escape(str(path))):
        _read(path)


def test_wrong_format_name(tmp_path):
    path = _write(tmp_path / "f.npz", meta={"format": "other.format", "version": 1})
    with pytest.raises(ValueError, match="format"):
        _read(path)


@pytest.mark.parametrize("version", [2, 0, "1", None])
def test_wrong_version(tmp_path, version):
    path = _write(tmp_path / "f.npz", meta={"format": FMT, "version": version})
    with pytest.raises(ValueError, match="version"):
        _read(path)


def test_missing_entry(tmp_path):
    arr = _arrays()
    del arr["b"]
    with pytest.raises(ValueError, match=r"missing entries.*'b'"):
        _read(_write(tmp_path / "f.npz", arr))


def test_extra_entry(tmp_path):
    arr = _arrays()
    arr["extra"] = np.zeros(2)
    with pytest.raises(ValueError, match=r"unexpected entries.*'extra'"):
        _read(_write(tmp_path / "f.npz", arr))


@pytest.mark.parametrize(
    "name,value,pattern",
    [
        ("w", np.zeros((5, 4)), "'w'.*axis 1"),  # fixed size 3 violated
        ("w", np.zeros(15), "'w'.*dimensions"),  # wrong rank
        ("b", np.zeros(4), "'b'.*n=4"),  # named size disagrees with w
        ("mask", np.ones((2, 3), dtype=bool), "'mask'"),
    ],
)
def test_wrong_shape(tmp_path, name, value, pattern):
    arr = _arrays()
    arr[name] = value
    with pytest.raises(ValueError, match=pattern):
        _read(_write(tmp_path / "f.npz", arr))


@pytest.mark.parametrize(
    "name,value",
    [("w", np.zeros((5, 3), dtype=np.complex128)), ("idx", np.zeros(7)), ("mask", np.zeros((2, 2)))],
)
def test_wrong_dtype(tmp_path, name, value):
    arr = _arrays()
    arr[name] = value
    with pytest.raises(ValueError, match=f"'{name}'.*dtype"):
        _read(_write(tmp_path / "f.npz", arr))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("name", ["w", "b"])
def test_non_finite_values(tmp_path, bad, name):
    arr = _arrays()
    arr[name].flat[2] = bad
    with pytest.raises(ValueError, match=f"'{name}'.*non-finite"):
        _read(_write(tmp_path / "f.npz", arr))


def test_atomic_writes_get_the_usual_file_mode(tmp_path):
    """Run files are shared on clusters: the temporary file's owner-only mode must not leak into the result."""
    import os

    mask = os.umask(0)
    os.umask(mask)
    _io.write_json(tmp_path / "x.json", {"a": 1})
    _io.write_npz(tmp_path / "x.npz", {"v": np.zeros(3)}, {"format": "t", "version": 1})
    for name in ("x.json", "x.npz"):
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o666 & ~mask
