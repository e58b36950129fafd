"""The seconds JAX has spent preparing programs in this process: tracing, lowering and compiling (its monitoring
events), so that work timed around jitted code that compiles on its first call (the error target's checks and
refits) can report its compilation apart, as the solver reports its own programs'."""

from __future__ import annotations

import threading

import jax.monitoring

#: JAX's duration events of preparing a program (a cache hit emits none of them)
EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)

_lock = threading.Lock()
_state = {"seconds": 0.0, "listening": False}


def _on_event(event: str, duration: float, **_: object) -> None:
    if event in EVENTS:
        with _lock:
            _state["seconds"] += float(duration)


def compile_seconds() -> float:
    """JAX's preparation time so far in this process (seconds, since the first call of this function: the listener
    is registered then, once)."""
    with _lock:
        if not _state["listening"]:
            jax.monitoring.register_event_duration_secs_listener(_on_event)
            _state["listening"] = True
        return _state["seconds"]
