"""Force law of a differential pair of hybrid magnets, (4)-(8), its linearisation (13)-(14), the
closed-form inverse used by the actuators, and the fit of the force-law parameters to an operating
point (Table 1).

Conventions (paper): ``d`` (m) is the rotor position inside the full gap, the lower magnetic gap is
``k2 + d`` and the upper one ``k1 - d``; positive current strengthens the upper magnet; the force
(N) is positive along the pair's direction (towards the upper magnet).  ``a`` (N m^2 / A^2) is the
gain factor and ``h0`` (A) the magnetic tension of the permanent magnet in (4).

All functions are vectorised over numpy broadcasting and never return NaN for gaps > 0.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.optimize import brentq

#: Smallest magnetic gap (m) used by the inverse: a measured position beyond a pole face is
#: treated as this gap, so the inverse stays finite.
MIN_GAP_M = 1e-6


def hybrid_force(i, d, a, h0, k1, k2):
    """Force of one differential pair, (8): ``a [(i+H0)^2/(k1-d)^2 - (H0-i)^2/(k2+d)^2]`` (N)."""
    i = np.asarray(i, dtype=float)
    d = np.asarray(d, dtype=float)
    return a * ((i + h0) ** 2 / (k1 - d) ** 2 - (h0 - i) ** 2 / (k2 + d) ** 2)


def force_gradients(i, d, a, h0, k1, k2):
    """Current gain and position stiffness of (8) at ``(i, d)``, (13)-(14).

    Returns
    -------
    k_i : ndarray
        dF/di (N/A).
    k_s : ndarray
        dF/dd (N/m); positive: the permanent-magnet stiffness is negative in the mechanical sense.
    """
    i = np.asarray(i, dtype=float)
    d = np.asarray(d, dtype=float)
    gap_upper = k1 - d
    gap_lower = k2 + d
    k_i = 2.0 * a * ((i + h0) / gap_upper**2 + (h0 - i) / gap_lower**2)
    k_s = 2.0 * a * ((i + h0) ** 2 / gap_upper**3 + (h0 - i) ** 2 / gap_lower**3)
    return k_i, k_s


def force_increment_coefficients(d, a, h0, k1, k2):
    """``(alpha, beta)`` of ``F(i, d) - F(0, d) = alpha i^2 + beta i`` (N/A^2, N/A).

    Gaps below :data:`MIN_GAP_M` are clamped to it.
    """
    d = np.asarray(d, dtype=float)
    inv_upper = 1.0 / np.maximum(k1 - d, MIN_GAP_M) ** 2
    inv_lower = 1.0 / np.maximum(k2 + d, MIN_GAP_M) ** 2
    alpha = a * (inv_upper - inv_lower)
    beta = 2.0 * a * h0 * (inv_upper + inv_lower)
    return alpha, beta


def force_increment_range(d, limit, a, h0, k1, k2):
    """Smallest and largest force increment ``F_hyb(i, d) - F_hyb(0, d)`` (N) with
    ``|i| <= limit`` (A), per pair: the increment ``alpha i^2 + beta i`` at ``i = -limit`` and
    ``+limit`` (monotone there: ``beta`` dominates within the current limits).

    Returns
    -------
    f_min, f_max : ndarray
    """
    alpha, beta = force_increment_coefficients(d, a, h0, k1, k2)
    limit = np.asarray(limit, dtype=float)
    square = alpha * limit * limit
    ends = (square - beta * limit, square + beta * limit)
    return np.minimum(*ends), np.maximum(*ends)


def current_for_force_increment(f, d, a, h0, k1, k2, coefficients=None):
    """Current ``i`` with ``F_hyb(i, d) - F_hyb(0, d) = f``: closed-form inverse of (8).

    The increment is the quadratic ``alpha i^2 + beta i = f`` (see
    :func:`force_increment_coefficients`); the root through ``i(0) = 0`` is taken in the
    cancellation-free form ``i = 2 f / (beta + sqrt(beta^2 + 4 alpha f))``.  Where the
    discriminant is negative the force cannot be reached at any current; there ``i`` is the
    current of the extreme force in that direction, ``-beta / (2 alpha)``, and ``reachable`` is
    False, so the caller can saturate.

    Parameters
    ----------
    f : array_like
        Force increments (N) along the pair direction.
    d : array_like
        Rotor positions in the gap (m).
    a, h0, k1, k2 : array_like
        Force-law parameters of (8).
    coefficients : (alpha, beta), optional
        `force_increment_coefficients` of (d, a, h0, k1, k2), where the caller has them.

    Returns
    -------
    current : ndarray
        Coil current (A), finite everywhere.
    reachable : ndarray of bool
        False where no current produces ``f``.
    """
    f = np.asarray(f, dtype=float)
    alpha, beta = (force_increment_coefficients(d, a, h0, k1, k2) if coefficients is None
                   else coefficients)
    disc = beta * beta + 4.0 * alpha * f
    reachable = disc >= 0.0
    root = np.sqrt(np.maximum(disc, 0.0))
    # beta > 0 and root >= 0, so the denominator is >= beta > 0: no cancellation, no division
    # by zero.
    current = 2.0 * f / (beta + root)
    if not np.all(reachable):
        with np.errstate(divide="ignore", invalid="ignore"):
            extreme = -beta / (2.0 * alpha)
        current = np.where(reachable, current, extreme)
    return current, reachable


class ForceLawFit(NamedTuple):
    """Parameters of (8) for one pair: ``a`` (N m^2/A^2), ``h0`` (A), ``k1``, ``k2`` (m)."""

    a: float
    h0: float
    k1: float
    k2: float


def fit_force_law(k_i, k_s, weight_n, d_op_m, k2_m) -> ForceLawFit:
    """Force-law parameters of one pair from its operating point (Table 1 per pair).

    Unknowns ``k1`` and ``c = a H0^2`` follow from the two conditions at zero current

    - ``F(0, d_op) = c [1/g_u^2 - 1/g_l^2] = weight_n`` (the permanent magnets carry the load),
    - ``k_s = 2 c [1/g_u^3 + 1/g_l^3]`` (14),

    with ``g_l = k2 + d_op`` (known) and ``g_u = k1 - d_op`` (unknown); their ratio
    ``k_s / weight_n = 2 (1/g_u^3 + 1/g_l^3) / (1/g_u^2 - 1/g_l^2)`` is solved for ``g_u``.
    It can have two roots in ``0 < g_u < g_l``; the one with ``d_op < d_max = k1 - k2``
    (``g_u > k2``) is kept (the larger if both qualify).  Then ``k_i`` (13) gives
    ``a H0 = k_i / (2 (1/g_u^2 + 1/g_l^2))``, ``H0 = c / (a H0)`` and ``a = c / H0^2``.
    With ``weight_n == 0`` (centering pairs) the operating point is the middle:
    ``g_u = g_l``, ``c = k_s g^3 / 4``, ``a H0 = k_i g^2 / 4``.

    Parameters
    ----------
    k_i : float
        Current gain of the pair at (d_op, 0 A) (N/A).
    k_s : float
        Position stiffness of the pair at (d_op, 0 A) (N/m).
    weight_n : float
        Force the permanent magnets carry at zero current (N), >= 0.
    d_op_m : float
        Operating point x1^b (m).
    k2_m : float
        ``k2 = d_min`` (m): the free assumption.

    Raises
    ------
    ValueError
        If no root satisfies the conditions.
    """
    if k_i <= 0 or k_s <= 0 or weight_n < 0 or d_op_m <= 0 or k2_m <= 0:
        raise ValueError(
            f"fit_force_law: expected k_i > 0, k_s > 0, weight_n >= 0, d_op_m > 0, k2_m > 0, "
            f"got k_i={k_i}, k_s={k_s}, weight_n={weight_n}, d_op_m={d_op_m}, k2_m={k2_m}")
    g_l = k2_m + d_op_m
    if weight_n == 0.0:
        g_u = g_l
        c = k_s * g_l**3 / 4.0
    else:
        target = k_s / weight_n

        def ratio_error(g_u):
            return 2.0 * (g_u**-3 + g_l**-3) / (g_u**-2 - g_l**-2) - target

        # ratio -> inf at g_u -> 0 and g_u -> g_l; one minimum in between.
        grid = np.linspace(1e-3 * g_l, (1 - 1e-9) * g_l, 4001)
        values = np.array([ratio_error(g) for g in grid])
        roots = [brentq(ratio_error, grid[n], grid[n + 1], xtol=1e-16, rtol=1e-15)
                 for n in np.nonzero(np.sign(values[:-1]) != np.sign(values[1:]))[0]]
        valid = [g for g in roots if g > k2_m]
        if not valid:
            raise ValueError(
                f"fit_force_law: no upper gap g_u in (k2, k2 + d_op) = ({k2_m}, {g_l}) m gives "
                f"k_s / weight = {target:.6g} 1/m (roots found: {roots}); choose another k2_m")
        g_u = max(valid)
        c = weight_n / (g_u**-2 - g_l**-2)
    a_h0 = k_i / (2.0 * (g_u**-2 + g_l**-2))
    h0 = c / a_h0
    return ForceLawFit(a=float(c / h0**2), h0=float(h0), k1=float(g_u + d_op_m), k2=float(k2_m))
