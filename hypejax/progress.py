"""Progress from inside long computations, jitted or not.

Training loops call :func:`tick` once per generation or update; it reaches
every sink installed with :func:`to` when the step runs (inside ``jit``
through ``jax.debug.callback``, so a compiled program keeps reporting to
whichever sink is current when it is called, and under ``vmap`` each batch
element reports on its own). With no sink installed a tick costs one host
callback and does nothing. :class:`Throttle` turns the stream into a line
every few seconds::

    with progress.to(progress.Throttle(print, every_s=5.0)):
        train(key)   # "es generation 12/30: best_fitness 0.41, ..."
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import threading
import time
from typing import Any, Callable, Iterator

import jax
import numpy as np

__all__ = ["Update", "tick", "emit", "to", "Throttle"]

# The installed sinks. Host callbacks run on XLA's threads, so a context
# variable would not reach them: a locked list scoped by :func:`to` does.
_sinks: list[Callable[["Update"], None]] = []
_lock = threading.Lock()


@dataclasses.dataclass(frozen=True)
class Update:
    """One step of a long computation: ``step`` of ``total`` (1-based) of the
    computation named ``label``, with scalar ``values`` (floats)."""

    label: str
    step: int
    total: int
    values: dict


def emit(label: str, step: int, total: int, **values: Any) -> None:
    """Report an :class:`Update` to the current sinks (host side)."""
    with _lock:
        sinks = list(_sinks)
    if not sinks:
        return
    u = Update(label, int(step), int(total), {k: float(np.asarray(v)) for k, v in values.items()})
    for fn in sinks:
        fn(u)


def _from_device(label: str, total: int, step: Any, values: dict) -> None:
    emit(label, int(np.asarray(step)) + 1, total, **values)


def tick(label: str, step: Any, total: int, **values: Any) -> None:
    """Report 0-based ``step`` of ``total`` (int32 scalar; may be traced) with
    scalar ``values`` (may be traced). Safe inside ``jit``, ``scan``,
    ``while_loop`` and ``vmap``; changes no result."""
    jax.debug.callback(functools.partial(_from_device, label, int(total)), step, values)


@contextlib.contextmanager
def to(sink: Callable[[Update], None]) -> Iterator[None]:
    """Send every :class:`Update` to ``sink`` inside the ``with`` block."""
    with _lock:
        _sinks.append(sink)
    try:
        yield
    finally:
        with _lock:
            _sinks.remove(sink)


class Throttle:
    """A sink that passes a line ``"label step/total: k v, ..."`` to ``say``
    at most every ``every_s`` seconds (the first update of a label at once)."""

    def __init__(self, say: Callable[[str], None], every_s: float = 5.0):
        self.say, self.every_s = say, float(every_s)
        self._last: float | None = None
        self._labels: set[str] = set()
        self._lock = threading.Lock()

    def __call__(self, u: Update) -> None:
        now = time.monotonic()
        with self._lock:
            new = u.label not in self._labels
            if not new and self._last is not None and now - self._last < self.every_s:
                return
            self._labels.add(u.label)
            self._last = now
        vals = ", ".join(f"{k} {v:.4g}" for k, v in u.values.items())
        self.say(f"{u.label} {u.step}/{u.total}" + (f": {vals}" if vals else ""))
