"""Pickle-free array files: ``.npz`` with a JSON metadata entry, written atomically, read against a schema.

Every file carries ``__meta__``, a 0-d unicode array holding JSON with a ``format`` name and ``version``.
Files are always opened with ``allow_pickle=False``; an object array, a missing or extra entry, a wrong
shape, dtype or non-finite value is refused with a message that names the file and the entry.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
import zipfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO

import numpy as np

META_KEY = "__meta__"
MAX_FILE_BYTES = 4 * 1024**3


def write_json(path: str | os.PathLike, data: object) -> None:
    """Write JSON atomically (temporary file in the same folder, fsync, rename)."""
    _atomic_write(Path(path), json.dumps(data, indent=2, sort_keys=True, allow_nan=False).encode() + b"\n")


def write_npz(path: str | os.PathLike, arrays: Mapping[str, np.ndarray], meta: Mapping[str, object]) -> None:
    """Write ``arrays`` and ``meta`` (which must name ``format`` and ``version``) atomically to ``path``."""
    if "format" not in meta or "version" not in meta:
        raise ValueError("meta: expected the keys 'format' and 'version'")
    path = Path(path)
    payload = {k: np.asarray(a) for k, a in arrays.items()}
    for k, a in payload.items():
        if a.dtype == object:
            raise ValueError(f"{k}: object arrays are not stored (pickle-free files only)")
    payload[META_KEY] = np.array(json.dumps(dict(meta), sort_keys=True, allow_nan=False))
    with _atomic(path) as fh:
        np.savez(fh, **payload)


def read_npz(
    path: str | os.PathLike,
    fmt: str,
    schema: Mapping[str, tuple[tuple[int | str | None, ...], str]],
    *,
    versions: tuple[int, ...] = (1,),
    require_finite: bool = True,
) -> tuple[dict[str, np.ndarray], dict]:
    """Read and check a file written by :func:`write_npz`.

    Args:
        path: the file.
        fmt: the expected ``format`` name in its metadata.
        schema: entry name -> (shape, dtype kind), with shape items an int (exact), a str (a named size that
            must agree across entries, and is returned in the metadata under ``"sizes"``) or None (any);
            dtype kind ``"f"`` (float), ``"i"`` (integer) or ``"b"`` (bool).
        versions: accepted format versions.
        require_finite: refuse NaN or infinite floats.
    Returns:
        (arrays, metadata).
    """
    arrays, meta = _open(path)
    if not isinstance(meta, dict) or meta.get("format") != fmt:
        raise ValueError(
            f"{path}: expected format {fmt!r}, got {meta.get('format') if isinstance(meta, dict) else meta!r}"
        )
    if meta.get("version") not in versions:
        raise ValueError(f"{path}: expected format version in {list(versions)}, got {meta.get('version')!r}")
    missing = set(schema) - set(arrays)
    extra = set(arrays) - set(schema)
    if missing:
        raise ValueError(f"{path}: missing entries {sorted(missing)}")
    if extra:
        raise ValueError(f"{path}: unexpected entries {sorted(extra)}")
    sizes: dict[str, int] = {}
    for name, (shape, kind) in schema.items():
        arr = arrays[name]
        if arr.dtype.kind != kind and not (kind == "f" and arr.dtype.kind == "i"):
            raise ValueError(f"{path}: entry {name!r}: expected dtype kind {kind!r}, got {arr.dtype}")
        if arr.ndim != len(shape):
            raise ValueError(f"{path}: entry {name!r}: expected {len(shape)} dimensions, got shape {arr.shape}")
        for axis, (want, got) in enumerate(zip(shape, arr.shape, strict=True)):
            if isinstance(want, int) and want != got:
                raise ValueError(f"{path}: entry {name!r}: expected size {want} on axis {axis}, got shape {arr.shape}")
            if isinstance(want, str):
                if sizes.setdefault(want, got) != got:
                    raise ValueError(
                        f"{path}: entry {name!r}: size {want}={got} on axis {axis} disagrees with {sizes[want]} elsewhere"
                    )
        if require_finite and kind == "f" and not np.all(np.isfinite(arr)):
            raise ValueError(f"{path}: entry {name!r}: non-finite values")
    meta["sizes"] = sizes
    return arrays, meta


def entry_names(path: str | os.PathLike) -> set[str]:
    """The array entries of an mfcx file (opened safely, nothing checked beyond readability)."""
    return set(_open(path)[0])


def _open(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict]:
    """Open an ``.npz`` without pickle: (arrays, metadata), refusing unreadable or non-mfcx files."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    if path.stat().st_size > MAX_FILE_BYTES:
        raise ValueError(f"{path}: file is larger than {MAX_FILE_BYTES} bytes, refused")
    try:
        loaded = np.load(path, allow_pickle=False)
        if not isinstance(loaded, np.lib.npyio.NpzFile):
            raise ValueError(f"{path}: not an mfcx file (a plain array, not an .npz archive)")
        with loaded as data:
            names = set(data.files)
            if META_KEY not in names:
                raise ValueError(f"{path}: not an mfcx file (no metadata entry)")
            meta = json.loads(str(data[META_KEY][()]))
            arrays = {k: data[k] for k in names - {META_KEY}}
    except ValueError as exc:
        if str(exc).startswith(str(path)):
            raise
        raise ValueError(f"{path}: unreadable or unsafe array file ({exc})") from None
    except (OSError, zipfile.BadZipFile, EOFError, KeyError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: corrupted or truncated file ({type(exc).__name__}: {exc})") from None
    return arrays, meta


def _atomic_write(path: Path, data: bytes) -> None:
    with _atomic(path) as fh:
        fh.write(data)


@contextlib.contextmanager
def _atomic(path: Path) -> Iterator[IO[bytes]]:
    """Yield a temporary file beside ``path``; on success fsync it and rename it onto ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
