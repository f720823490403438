"""Allocation of the generalised force over the coil pairs that still follow their references
(a failed pair, README "A failed coil pair").  No rclpy.

With every pair healthy the allocation is J_BAF = A (A^T A)^-1, the minimum-norm solution of
A^T F_A = F_q (3).  With pairs left out (their force F_f given: zero for an open winding, the
force of the stuck current otherwise) the remaining pairs r take the minimum-norm solution of

    A_r^T F_r = F_q - A_f^T F_f                                                        (3)

``F_r = J_r (F_q - A_f^T F_f)`` with ``J_r = pinv(A_r^T)`` (= A_r (A_r^T A_r)^-1 where A_r has
rank 5).  Where A_r has rank < 5 (the only centering pair of an axis lost) the pseudo-inverse
is the least-squares answer: the DOF outside the range of A_r^T get no force (`controllable`).
Current limits: a pair outside its reachable force range is held at the bound and the rest is
solved again over the others (`bounded_minimum_norm`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["bounded_minimum_norm", "controllable_dof", "reduced_allocation"]

#: A DOF counts as controllable if the remaining pairs reproduce its unit force to this share.
CONTROLLABLE_TOLERANCE = 1e-6


def _pairs_mask(n: int, failed) -> np.ndarray:
    failed = tuple(failed)
    if not all(isinstance(j, (int, np.integer)) and 0 <= j < n for j in failed):
        raise ValueError(f"failed pairs: expected indices 0..{n - 1}, got {failed!r}")
    keep = np.ones(n, bool)
    keep[list(failed)] = False
    return keep


def reduced_allocation(a_actuators, failed) -> np.ndarray:
    """J (n, 5) with ``F_A = J F_q`` over the pairs not in `failed`, zero rows for those (3).

    Parameters
    ----------
    a_actuators : array_like (n, 5)
        The pairs' rows A (DESIGN.md conventions).
    failed : iterable of int
        Pairs (0-based) that take no share.
    """
    a = np.asarray(a_actuators, dtype=float)
    keep = _pairs_mask(a.shape[0], failed)
    j = np.zeros_like(a)
    if keep.any():
        j[keep] = np.linalg.pinv(a[keep].T)          # minimum norm (least squares if rank < 5)
    return j


def controllable_dof(a_actuators, failed) -> np.ndarray:
    """(5,) bool: the DOF the pairs not in `failed` can still push (A^T J e_i = e_i)."""
    a = np.asarray(a_actuators, dtype=float)
    projector = a.T @ reduced_allocation(a, failed)
    return np.abs(np.diag(projector) - 1.0) < CONTROLLABLE_TOLERANCE


def bounded_minimum_norm(a_actuators, f_q, lo, hi, free):
    """Pair forces with ``A^T F_A = f_q`` as closely as the bounds allow.

    The minimum-norm solution over the `free` pairs; a pair beyond its range [lo, hi] is held
    at the bound it crossed (the worst first) and the rest solved again over the others, at
    most once per free pair.

    Parameters
    ----------
    a_actuators : array_like (n, 5)
    f_q : array_like (5,)
        Generalised force the free pairs must make (N, N m): the command less what the other
        pairs contribute.
    lo, hi : array_like (n,)
        Reachable force range of each pair (N).
    free : array_like (n,) of bool
        Pairs that take a share.

    Returns
    -------
    f_pair : ndarray (n,)
        Forces of the free pairs (zero elsewhere), within [lo, hi].
    held : ndarray (n,) of bool
        Free pairs held at a bound.
    unmet : ndarray (5,)
        ``f_q - A^T f_pair`` (N, N m): what the bounded pairs cannot make.
    """
    a = np.asarray(a_actuators, dtype=float)
    f_q = np.asarray(f_q, dtype=float)
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    solve = np.asarray(free, dtype=bool).copy()
    f = np.zeros(a.shape[0])
    held = np.zeros(a.shape[0], bool)
    for _ in range(int(solve.sum())):
        f[solve] = np.linalg.pinv(a[solve].T) @ (f_q - a[held].T @ f[held])
        excess = np.where(solve, np.maximum(f - hi, lo - f), 0.0)
        worst = int(np.argmax(excess))
        if excess[worst] <= 0.0:
            break
        f[worst] = min(max(f[worst], lo[worst]), hi[worst])
        solve[worst] = False
        held[worst] = True
    return f, held, f_q - a.T @ f
