"""Tiny linear algebra on tuples of floats, for the per-step code.

For the 2 x 2 and 2 x 3 matrices of the core node, plain Python arithmetic is several times
faster than numpy (whose per-call overhead is about a microsecond). Matrices are tuples of row
tuples; vectors are lists or tuples. Sizes other than 2 fall back to generic loops or numpy.
"""

from __future__ import annotations

import math
from operator import mul

import numpy as np


def mat(a) -> tuple[tuple[float, ...], ...]:
    """A numpy array (or nested sequence) as a tuple of row tuples of Python floats."""
    arr = np.asarray(a, dtype=float)
    if arr.ndim == 1:
        arr = arr.reshape(-1, 1)
    return tuple(tuple(float(x) for x in row) for row in arr)


def vec(a) -> list[float]:
    return [float(x) for x in np.asarray(a, dtype=float).ravel()]


def mv(M, v) -> list[float]:
    """M @ v."""
    if len(v) == 2:
        v0, v1 = v
        return [r[0] * v0 + r[1] * v1 for r in M]
    return [sum(map(mul, r, v)) for r in M]


def add(a, b) -> list[float]:
    return [x + y for x, y in zip(a, b)]


def add3(a, b, c) -> list[float]:
    return [x + y + z for x, y, z in zip(a, b, c)]


def scale(k: float, a) -> list[float]:
    return [k * x for x in a]


def norm(a) -> float:
    if len(a) == 2:
        return math.hypot(a[0], a[1])
    return math.sqrt(sum(x * x for x in a))


def transpose(M):
    return tuple(zip(*M))


def mm(A, B):
    """A @ B."""
    Bt = tuple(zip(*B))
    return tuple(tuple(sum(map(mul, r, c)) for c in Bt) for r in A)


def inv(G):
    """Inverse of a square matrix (closed form for 2 x 2)."""
    if len(G) == 2:
        (a, b), (c, d) = G
        det = a * d - b * c
        if det == 0.0 or not math.isfinite(det):
            raise np.linalg.LinAlgError("singular 2x2 matrix")
        k = 1.0 / det
        return ((d * k, -b * k), (-c * k, a * k))
    return mat(np.linalg.inv(np.array(G)))


def norm2(M) -> float:
    """Spectral norm (largest singular value), closed form when M has 2 columns."""
    if M and len(M[0]) == 2:
        a = sum(r[0] * r[0] for r in M)
        b = sum(r[0] * r[1] for r in M)
        d = sum(r[1] * r[1] for r in M)
        h = 0.5 * (a + d)
        return math.sqrt(h + math.sqrt(max(0.25 * (a - d) ** 2 + b * b, 0.0)))
    return float(np.linalg.norm(np.array(M, dtype=float), 2))
