"""Pickle-free array files: ``.npz`` with a JSON metadata entry, written atomically, read against a schema.

Every file carries ``__meta__``, a 0-d unicode array holding JSON with a ``format`` name and ``version``.
Files are always opened with ``allow_pickle=False``, nothing in them is ever evaluated, and they are checked
from the zip directory and the ``.npy`` headers before any data is decompressed: an object array (pickle), a
non-numeric dtype, a member that is not ``NAME.npy``, arrays declaring more than ``MFCX_MAX_ARRAY_BYTES``, a
truncated or bit-flipped archive (zip CRC), an unknown format or version, a missing or extra entry, a wrong
shape, dtype or non-finite value: each is refused with one ``ValueError`` line that names the file.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import stat
import tempfile
import zipfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO

import numpy as np

META_KEY = "__meta__"
MAX_FILE_BYTES = 4 * 1024**3  # a larger file is refused without being opened
MAX_ARRAY_BYTES = 8 * 1024**3  # the arrays of one file, uncompressed, as the archive declares them
MAX_HEADER_BYTES = 10_000  # of one .npy member's header


def write_json(path: str | os.PathLike, data: object) -> None:
    """Write JSON atomically (temporary file in the same folder, fsync, rename)."""
    _atomic_write(Path(path), json.dumps(data, indent=2, sort_keys=True, allow_nan=False).encode() + b"\n")


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write text (UTF-8) atomically, like :func:`write_json`."""
    _atomic_write(Path(path), text.encode())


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
    max_bytes: int | None = None,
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
        max_bytes: refuse a file whose arrays would take more than this many bytes in memory (default
            :func:`array_limit`); checked from the sizes the archive declares, before anything is
            decompressed.
    Returns:
        (arrays, metadata).
    Raises:
        ValueError: one line naming the file and what is wrong with it.
    """
    arrays, meta = _open(path, max_bytes)
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: expected format {fmt!r}, got metadata {_short(meta)} (not a JSON object)")
    if meta.get("format") != fmt:
        raise ValueError(f"{path}: expected format {fmt!r}, got {_short(meta.get('format'))}")
    version = meta.get("version")
    if type(version) is not int or version not in versions:
        newer = type(version) is int and version > max(versions)
        raise ValueError(
            f"{path}: expected format version {' or '.join(map(str, versions))} of {fmt!r}, got {_short(version)}"
            + (" (written by a newer mfcx: upgrade to read it)" if newer else "")
        )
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
            raise ValueError(f"{path}: entry {name!r}: non-finite values (NaN or infinity)")
    meta["sizes"] = sizes
    return arrays, meta


def read_states(path: str | os.PathLike, state_dim: int, name: str = "--x0") -> np.ndarray:
    """Initial states (N, ``state_dim``) from an ``.npz`` holding an array ``x0``: a plain ``np.savez(path, x0=X)``
    or an mfcx results file that has one (a run's ``solution.npz``).

    Checked like every array file (no pickle, plain dtypes, sizes from the zip directory first, CRC), then: a
    float or integer (N, state_dim) array, N >= 1, finite. Refusals are one ``ValueError`` line naming ``name``.
    """
    try:
        arrays, _meta = _open(path, None, plain=True)
    except ValueError as exc:
        raise ValueError(f"{name}: {exc}") from None
    if "x0" not in arrays:
        raise ValueError(
            f"{name}: {path}: expected an array named x0 (e.g. np.savez(path, x0=states)), got entries "
            f"{sorted(arrays) or 'none'}"
        )
    x0 = arrays["x0"]
    if x0.dtype.kind not in "iuf":
        raise ValueError(f"{name}: {path}: x0: expected a float array, got dtype {x0.dtype}")
    if x0.ndim != 2 or x0.shape[0] < 1 or x0.shape[1] != state_dim:
        raise ValueError(
            f"{name}: {path}: x0: expected shape (N, {state_dim}) (agents x the state dimension), got {x0.shape}"
        )
    x0 = x0.astype(np.float64)
    if not np.all(np.isfinite(x0)):
        raise ValueError(f"{name}: {path}: x0: non-finite values (NaN or infinity)")
    return x0


def file_digest(path: str | os.PathLike) -> str:
    """SHA-256 of a file's bytes, read in 4 MiB pieces (shard files can be large)."""
    import hashlib

    h = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def entry_names(path: str | os.PathLike) -> set[str]:
    """The array entries of an mfcx file, from its zip directory alone (nothing decompressed)."""
    return set(_open(path, None, names_only=True)[0])


def read_meta(path: str | os.PathLike) -> dict:
    """The metadata of an mfcx file alone (its arrays are checked for size but not decompressed)."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as zf:
            infos = _members(path, zf, array_limit())
            if META_KEY not in infos:
                raise ValueError(f"{path}: not an mfcx file (no metadata entry)")
            meta_arr = _read_member(path, zf, META_KEY, infos[META_KEY], array_limit())
        meta = json.loads(str(meta_arr[()]), parse_constant=_refuse_json_constant)
    except ValueError as exc:
        if str(exc).startswith(f"{path}:"):
            raise
        raise ValueError(f"{path}: corrupted or unsafe array file ({_reason(exc)})") from None
    except Exception as exc:  # zipfile, zlib and the OS raise many kinds: all mean "unreadable"
        raise ValueError(f"{path}: corrupted or truncated file ({_reason(exc)})") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: not an mfcx file (the metadata is not a JSON object)")
    return meta


def array_limit() -> int:
    """The cap on one file's arrays, in bytes: ``$MFCX_MAX_ARRAY_BYTES`` when set, else :data:`MAX_ARRAY_BYTES`."""
    text = os.environ.get("MFCX_MAX_ARRAY_BYTES", "").strip()
    if not text:
        return MAX_ARRAY_BYTES
    try:
        out = int(float(text))
    except ValueError:
        out = 0
    if out < 1:
        raise ValueError(f"MFCX_MAX_ARRAY_BYTES: expected a positive number of bytes, got {text[:40]!r}")
    return out


def _short(value: object, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _refuse_json_constant(name: str) -> None:
    raise ValueError(f"non-finite number {name} in the metadata")


def _open(
    path: str | os.PathLike, max_bytes: int | None, *, names_only: bool = False, plain: bool = False
) -> tuple[dict[str, np.ndarray], object]:
    """Open an ``.npz`` without pickle: (arrays, metadata), refusing unreadable, oversized or non-mfcx files.

    The zip directory is read first: every member must be a ``NAME.npy`` whose declared size (and the shape
    and dtype in its ``.npy`` header) fits ``max_bytes``, with a plain numeric dtype (the metadata entry: a
    0-d unicode string), before any data is decompressed. Every failure, whichever library raises it, is
    turned into one ``ValueError("<path>: ...")``.
    """
    path = Path(path)
    limit = array_limit() if max_bytes is None else int(max_bytes)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror or type(exc).__name__})") from None
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"{path}: not a regular file")
    if st.st_size > MAX_FILE_BYTES:
        raise ValueError(f"{path}: file is larger than {MAX_FILE_BYTES} bytes, refused")
    try:
        with path.open("rb") as fh:
            if fh.read(6) == b"\x93NUMPY":
                raise ValueError(f"{path}: not an mfcx file (a plain .npy array, not an .npz archive)")
            fh.seek(0)
            with zipfile.ZipFile(fh) as zf:
                infos = _members(path, zf, limit, plain)
                if names_only:
                    return dict.fromkeys(infos), None  # type: ignore[arg-type]
                arrays = {key: _read_member(path, zf, key, info, limit) for key, info in infos.items()}
        if plain and META_KEY not in arrays:
            return arrays, None
        meta_arr = arrays.pop(META_KEY)
        if meta_arr.dtype.kind != "U" or meta_arr.shape != ():
            raise ValueError(f"{path}: not an mfcx file (the metadata entry is not a JSON string)")
        meta = json.loads(str(meta_arr[()]), parse_constant=_refuse_json_constant)
    except ValueError as exc:
        if str(exc).startswith(f"{path}:"):
            raise
        raise ValueError(f"{path}: corrupted or unsafe array file ({_reason(exc)})") from None
    except Exception as exc:  # zipfile, zlib, numpy and the OS raise many kinds: all mean "unreadable"
        raise ValueError(f"{path}: corrupted or truncated file ({_reason(exc)})") from None
    return arrays, meta


def _reason(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text[:160]}" if text else type(exc).__name__


def _members(path: Path, zf: zipfile.ZipFile, limit: int, plain: bool = False) -> dict[str, zipfile.ZipInfo]:
    """The archive's members by entry name, checked from the zip directory alone (``plain``: no metadata needed)."""
    out: dict[str, zipfile.ZipInfo] = {}
    total = 0
    for info in zf.infolist():
        name = info.filename
        if info.is_dir() or not name.endswith(".npy") or "/" in name or "\\" in name:
            raise ValueError(f"{path}: not an mfcx file (unexpected archive member {_short(name)})")
        key = name[: -len(".npy")]
        if key in out:
            raise ValueError(f"{path}: not an mfcx file (archive member {_short(name)} appears twice)")
        if info.flag_bits & 0x1:
            raise ValueError(f"{path}: not an mfcx file (encrypted archive member {_short(name)})")
        total += info.file_size
        if total > limit:
            raise ValueError(
                f"{path}: oversized file: its arrays declare more than {limit} bytes uncompressed, refused "
                "(set MFCX_MAX_ARRAY_BYTES to raise the limit for a legitimately large run)"
            )
        out[key] = info
    if META_KEY not in out and not plain:
        raise ValueError(f"{path}: not an mfcx file (no metadata entry)")
    return out


def _read_member(path: Path, zf: zipfile.ZipFile, key: str, info: zipfile.ZipInfo, limit: int) -> np.ndarray:
    """One ``.npy`` member: header checked (dtype, declared size) before its data is read, CRC checked after."""
    where = f"{path}: entry {key!r}"
    with zf.open(info) as member:
        version = np.lib.format.read_magic(member)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(member, max_header_size=MAX_HEADER_BYTES)
        elif version == (2, 0):
            shape, _, dtype = np.lib.format.read_array_header_2_0(member, max_header_size=MAX_HEADER_BYTES)
        else:
            raise ValueError(f"{where}: unsupported .npy format version {version}")
        header_bytes = member.tell()
        allowed = "U" if key == META_KEY else "biuf"
        if dtype.hasobject:
            raise ValueError(f"{where}: an object array (pickled Python objects), refused: files are pickle-free")
        if dtype.names is not None or dtype.subdtype is not None or dtype.kind not in allowed:
            raise ValueError(f"{where}: dtype {dtype} is not allowed (plain bool, integer or float arrays only)")
        nbytes = math.prod(shape) * dtype.itemsize
        if nbytes > limit:
            raise ValueError(f"{where}: oversized: shape {shape} of {dtype} declares {nbytes} bytes, over {limit}")
        if header_bytes + nbytes != info.file_size:
            raise ValueError(
                f"{where}: shape {shape} of {dtype} needs {nbytes} bytes, the archive member holds "
                f"{info.file_size - header_bytes} (corrupted or truncated)"
            )
    with zf.open(info) as member:
        arr = np.lib.format.read_array(member, allow_pickle=False, max_header_size=MAX_HEADER_BYTES)
        if member.read(1):  # also reaches the end of the member, where zipfile checks the CRC
            raise ValueError(f"{where}: trailing data after the array (corrupted)")
    return arr


def _atomic_write(path: Path, data: bytes) -> None:
    with _atomic(path) as fh:
        fh.write(data)


@contextlib.contextmanager
def _atomic(path: Path) -> Iterator[IO[bytes]]:
    """Yield a temporary file beside ``path``; on success fsync it, rename it onto ``path`` and fsync the folder
    (so that the rename itself survives a power cut)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.chmod(fh.fileno(), 0o666 & ~_UMASK)  # as open() would create it (mkstemp makes it owner-only)
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def remove_stale_temporaries(folder: str | os.PathLike) -> list[Path]:
    """Delete the temporary files (``.NAME.*.tmp``, see :func:`_atomic`) that a writer killed mid-write left in
    ``folder``; returns them. Only for a folder that no other process is writing into (a run being resumed)."""
    stale = sorted(p for p in Path(folder).glob(".*.tmp") if p.is_file() and not p.is_symlink())
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _current_umask()


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # e.g. a platform without directory file descriptors
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
