"""The identity of a problem's parts: a digest of everything a user callable or a model computes with.

A saved ``a`` may be reused only by the problem it was computed for (paper §V-E), and a checkpoint resumed only
by the same problem; :meth:`mfcx.Problem.fingerprint` is what checks it. For the built-in models every number is
a field. A user's plain callable (``CustomDynamics(fn=...)``, ``CustomFeatures``, ``CustomKernel``, custom costs)
also depends on what it closes over, its defaults and the module globals it reads: two feature maps
``lambda x: S @ x`` with ``S = I`` and ``S = 5 I`` have the same code. :func:`digest` therefore hashes, recursively:

* a function's code (bytecode, constants, nested code objects, names), its closure cells, defaults and keyword
  defaults, and the globals its code names (modules by name, functions recursively, values by content);
* arrays (NumPy, JAX) by dtype, shape and bytes; numbers, strings, bytes, None by value; tuples, lists, dicts and
  sets element by element; equinox modules and dataclasses by type and fields; ``functools.partial`` by its
  function and arguments; bound methods by their function and instance; callables of installed libraries (jax,
  numpy, ...) by module and qualified name.

Anything else (an open file, a random generator, an object of unknown kind) makes the identity *unknown*: the
digest is None, and :func:`describe_unknown` says what could not be identified. Such a problem can still be
solved, but a reuse or a resume refuses it, unless the user names the callable's identity explicitly
(``identity="..."`` on the ``Custom*`` classes), promising that two callables with the same name compute the same.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import math
import sys
import types
from collections.abc import Callable

import numpy as np

DIGEST_CHARS = 16
# libraries whose callables are identified by module and qualified name (their code is not the user's to change)
LIBRARY_ROOTS = frozenset(
    {"jax", "jaxlib", "numpy", "math", "cmath", "operator", "functools", "builtins", "equinox", "optax", "scipy"}
)
MAX_DEPTH = 40


class UnknownIdentity(Exception):
    """Raised inside :func:`digest` for an object whose content cannot be established; carries a description."""


def digest(obj: object) -> str | None:
    """A stable hex digest of ``obj`` and everything it computes with, or None when that cannot be established."""
    try:
        return _Hasher().digest(obj)
    except UnknownIdentity:
        return None


def describe_unknown(obj: object, where: str = "the callable") -> str:
    """Why :func:`digest` of ``obj`` is None, naming the path to the culprit from ``where`` ("" when it is not)."""
    try:
        _Hasher().digest(obj, where)
    except UnknownIdentity as exc:
        return str(exc)
    return ""


def _is_library(obj: object) -> bool:
    module = getattr(obj, "__module__", None) or ""
    return module.split(".")[0] in LIBRARY_ROOTS


class _Hasher:
    def __init__(self) -> None:
        self._h = hashlib.sha256()
        self._seen: dict[int, int] = {}  # id -> position of first visit (cycles and shared objects hash as refs)
        self._keep: list[object] = []  # keeps visited objects alive so their ids stay unique during one digest

    def digest(self, obj: object, where: str = "the callable") -> str:
        self._visit(obj, 0, where)
        return self._h.hexdigest()[:DIGEST_CHARS]

    def _put(self, *parts: object) -> None:
        for part in parts:
            data = part if isinstance(part, bytes) else str(part).encode()
            self._h.update(len(data).to_bytes(8, "little"))
            self._h.update(data)

    def _visit(self, obj: object, depth: int, where: str) -> None:
        if depth > MAX_DEPTH:
            raise UnknownIdentity(f"{where}: nested more than {MAX_DEPTH} levels deep")
        # plain values
        if obj is None or isinstance(obj, (bool, int, str, bytes)):
            self._put(type(obj).__name__, obj)
            return
        if isinstance(obj, float):
            self._put("float", obj.hex() if math.isfinite(obj) else repr(obj))
            return
        if isinstance(obj, complex):
            self._put("complex", obj.real.hex(), obj.imag.hex())
            return
        if isinstance(obj, np.generic):
            self._put("np", obj.dtype.str, obj.tobytes())
            return
        if isinstance(obj, types.ModuleType):
            self._put("module", obj.__name__)
            return
        if isinstance(obj, type):
            self._put("type", obj.__module__, obj.__qualname__)
            return
        key = id(obj)
        if key in self._seen:
            self._put("ref", self._seen[key])
            return
        self._seen[key] = len(self._seen)
        self._keep.append(obj)
        self._visit_object(obj, depth + 1, where)

    def _visit_object(self, obj: object, depth: int, where: str) -> None:
        if _is_array(obj):
            arr = np.asarray(obj)
            if arr.dtype.kind not in "biufc":
                raise UnknownIdentity(f"{where}: an array of dtype {arr.dtype}")
            # by value, whatever the precision it is held in (float32 weights read back in float64 are the same)
            wide = {"b": np.bool_, "i": np.int64, "u": np.int64, "f": np.float64, "c": np.complex128}[arr.dtype.kind]
            self._put("array", arr.dtype.kind, arr.shape, np.ascontiguousarray(arr, dtype=wide).tobytes())
            return
        if isinstance(obj, (tuple, list)):
            self._put(type(obj).__name__, len(obj))
            for i, item in enumerate(obj):
                self._visit(item, depth, f"{where}[{i}]")
            return
        if isinstance(obj, (set, frozenset)):
            parts = sorted(_Hasher().digest_or_raise(x, f"{where} (an element)") for x in obj)
            self._put(type(obj).__name__, *parts)
            return
        if isinstance(obj, dict):
            self._put("dict", len(obj))
            for k, val in sorted(obj.items(), key=lambda kv: repr(kv[0])):
                self._visit(k, depth, f"{where} (a key)")
                self._visit(val, depth, f"{where}[{k!r}]")
            return
        if isinstance(obj, types.CodeType):
            self._visit_code(obj, depth, where)
            return
        if isinstance(obj, functools.partial):
            self._put("partial")
            self._visit(obj.func, depth, f"{where}.func")
            self._visit(obj.args, depth, f"{where}.args")
            self._visit(obj.keywords, depth, f"{where}.keywords")
            return
        if isinstance(obj, types.MethodType):
            self._put("method")
            self._visit(obj.__func__, depth, where)
            self._visit(obj.__self__, depth, f"{where}.__self__")
            return
        if isinstance(obj, types.FunctionType) and not _is_library(obj):
            self._visit_function(obj, depth, where)
            return
        if callable(obj) and _is_library(obj) and hasattr(obj, "__qualname__"):
            self._put("library", obj.__module__, obj.__qualname__)
            return
        if isinstance(obj, (types.BuiltinFunctionType, types.BuiltinMethodType)):
            self._put("builtin", getattr(obj, "__module__", ""), obj.__qualname__)
            return
        if dataclasses.is_dataclass(obj) and not isinstance(obj, type):  # equinox modules are dataclasses
            self._put("dataclass", type(obj).__module__, type(obj).__qualname__)
            names = [f.name for f in dataclasses.fields(obj)]
            # the Custom* models: an explicit identity="..." stands for the callable fn (the user's promise)
            named = "fn" in names and "identity" in names and getattr(obj, "identity", None) is not None
            for name in names:
                self._visit(name, depth, where)
                value = ("named", obj.identity) if named and name == "fn" else getattr(obj, name, None)
                self._visit(value, depth, f"{where}.{name}")
            return
        wrapped = getattr(obj, "__wrapped__", None)  # jax.jit and functools.wraps wrappers of a user function
        if wrapped is not None and callable(obj):
            self._put("wrapped", type(obj).__qualname__)
            self._visit(wrapped, depth, where)
            return
        state = getattr(obj, "__dict__", None)
        if isinstance(state, dict) and type(obj).__module__ not in ("builtins", "io", "_io"):
            self._put("object", type(obj).__module__, type(obj).__qualname__)
            self._visit(type(obj).__dict__.get("__call__"), depth, f"{where}.__call__")
            self._visit(dict(state), depth, where)
            return
        raise UnknownIdentity(f"{where}: an object of type {type(obj).__qualname__} whose content cannot be hashed")

    def digest_or_raise(self, obj: object, where: str) -> str:
        self._visit(obj, 0, where)
        return self._h.hexdigest()

    def _visit_function(self, fn: types.FunctionType, depth: int, where: str) -> None:
        name = getattr(fn, "__qualname__", "?")
        self._put("function", fn.__module__ or "", name)
        self._visit_code(fn.__code__, depth, f"{where} {name}")
        self._visit(fn.__defaults__, depth, f"{where} {name} (defaults)")
        self._visit(fn.__kwdefaults__, depth, f"{where} {name} (keyword defaults)")
        cells = fn.__closure__ or ()
        for var, cell in zip(fn.__code__.co_freevars, cells, strict=True):
            try:
                value = cell.cell_contents
            except ValueError:  # an empty cell (a variable not yet assigned)
                value = None
            self._put("free", var)
            self._visit(value, depth, f"{where} {name} (closes over {var!r})")
        g = fn.__globals__
        for gname in sorted(_global_names(fn.__code__)):
            if gname in g:
                self._put("global", gname)
                self._visit(g[gname], depth, f"{where} {name} (global {gname!r})")

    def _visit_code(self, code: types.CodeType, depth: int, where: str) -> None:
        self._put("code", code.co_code, code.co_names, code.co_varnames, code.co_freevars, code.co_argcount)
        for const in code.co_consts:
            self._visit(const, depth, where)


def _global_names(code: types.CodeType) -> set[str]:
    """The names a code object (and the code nested in it) may look up as globals."""
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            names |= _global_names(const)
    return names


def _is_array(obj: object) -> bool:
    if isinstance(obj, np.ndarray):
        return True
    jax = sys.modules.get("jax")
    return jax is not None and isinstance(obj, jax.Array)


def callable_identity(fn: Callable, identity: str | None) -> str | None:
    """The identity of a user callable for ``describe()``: the explicit ``identity`` when given, else :func:`digest`
    (None when it cannot be established), so that a model's own description tells two functions apart."""
    if identity is not None:
        return f"named:{identity}"
    return digest(fn)


def check_identity_name(name: str, identity: object) -> None:
    """``identity`` of a ``Custom*`` model: None or a non-empty string."""
    if identity is not None and (not isinstance(identity, str) or not identity.strip()):
        raise ValueError(f"{name}: expected None or a non-empty string naming the callable, got {identity!r}")


def settings_of(obj: object) -> dict:
    """A solver's or outer loop's type and EVERY field (dataclass or equinox module), generated so that no setting
    can drop out of a checkpoint's settings fingerprint; tuples become lists (JSON), nested solvers or loops
    their own settings."""
    out: dict = {"type": type(obj).__name__}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if isinstance(value, tuple):
            value = list(value)
        elif dataclasses.is_dataclass(value) and hasattr(value, "describe"):
            value = value.describe()
        out[f.name] = value
    return out
