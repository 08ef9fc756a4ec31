"""Weight initialisers that are safe inside jitted, vmapped training.

``flax.linen.initializers.orthogonal`` computes a QR factorisation through
LAPACK. On the CPU backend of jaxlib 0.10.2 a *batched* QR inside a jitted
program (e.g. ``jax.vmap(train)(keys)`` where ``train`` initialises its network)
can deadlock: the LAPACK FFI kernel splits the batch with ``ParallelBatchMap``
over the same thread pool that is running it and waits forever (seen here with
gdb: every worker in ``BlockingCounter::Wait`` under ``lapack_sgeqrf_ffi``).
:func:`orthogonal` draws from the same distribution (the Q factor of a Gaussian
matrix with the signs fixed so that diag(R) > 0, i.e. Haar on the orthogonal
group) by Gram-Schmidt in plain ``jnp`` ops, so it never calls LAPACK.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import jax
import jax.numpy as jnp


def orthogonal(scale: float = 1.0, column_axis: int = -1) -> Callable[..., jax.Array]:
    """An initialiser ``init(key, shape, dtype)`` like flax's ``orthogonal``.

    For a kernel of shape (..., n_out) the flattened (n_in, n_out) matrix has
    orthonormal columns (n_in >= n_out) or rows (n_in < n_out), times ``scale``.
    """
    if column_axis != -1:
        raise ValueError("only column_axis=-1 is supported")

    def init(key: jax.Array, shape: tuple[int, ...], dtype: Any = jnp.float32) -> jax.Array:
        if len(shape) < 2:
            raise ValueError(f"orthogonal init needs a shape of rank >= 2, got {shape}")
        n_rows, n_cols = math.prod(shape[:-1]), shape[-1]
        m, k = max(n_rows, n_cols), min(n_rows, n_cols)
        a = jax.random.normal(key, (m, k), jnp.float32)

        def body(j, q):
            v = a[:, j]
            # Two passes of classical Gram-Schmidt ("twice is enough") keep the
            # columns orthonormal to float32 precision. Columns >= j of q are 0.
            v = v - q @ (q.T @ v)
            v = v - q @ (q.T @ v)
            return q.at[:, j].set(v / jnp.linalg.norm(v))

        q = jax.lax.fori_loop(0, k, body, jnp.zeros((m, k), jnp.float32))
        if n_rows < n_cols:
            q = q.T
        return (scale * q).reshape(shape).astype(dtype)

    return init
