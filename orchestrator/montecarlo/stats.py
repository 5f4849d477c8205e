"""Proportions and risk ratios with confidence intervals.

The method, stated once: the risk ratio ``RR = p1 / p0`` (``p1`` equipped, ``p0`` unequipped)
has the 95 % interval ``[L1 / U0, U1 / L0]``, where ``[L1, U1]`` and ``[L0, U0]`` are the exact
Clopper-Pearson intervals of the two proportions, each at the level ``1 - alpha / 2``
(97.5 %). By Bonferroni's inequality both proportions lie in their intervals at once with
probability at least 95 %, and then the ratio lies in ``[L1 / U0, U1 / L0]``; this holds
whatever the dependence of the two samples, so it is valid for the paired design here (every
encounter flown with and without avoidance), and it is conservative (the coverage is above
95 %). It is defined with zero events: ``x1 = 0`` gives a lower bound of 0 and a finite upper
bound; ``x0 = 0`` an infinite upper bound (no unequipped events: nothing to reduce).

The Clopper-Pearson bounds are the beta quantiles
``L = B(alpha/2; x, n - x + 1)`` and ``U = B(1 - alpha/2; x + 1, n - x)`` (``L = 0`` for
``x = 0``, ``U = 1`` for ``x = n``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from scipy.special import betaincinv


def clopper_pearson(x: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper-Pearson) interval of a binomial proportion ``x / n`` at ``level``.

    Raises
    ------
    ValueError
        ``n < 1`` or ``x`` outside ``0 .. n`` or ``level`` outside (0, 1).
    """
    if n < 1 or not 0 <= x <= n or not 0.0 < level < 1.0:
        raise ValueError(f"clopper_pearson: need 0 <= x <= n, n >= 1, 0 < level < 1; got x={x}, n={n}, level={level}")
    a = 1.0 - level
    lo = 0.0 if x == 0 else float(betaincinv(x, n - x + 1, a / 2))
    hi = 1.0 if x == n else float(betaincinv(x + 1, n - x, 1 - a / 2))
    return lo, hi


@dataclass(frozen=True)
class RiskRatio:
    """``P(event | equipped) / P(event | unequipped)`` with its interval (see the module docstring).

    Attributes
    ----------
    x1, n1, x0, n0 : int
        Events and runs, equipped (1) and unequipped (0).
    p1, p0 : float or None
        The proportions (None without runs).
    p1_ci, p0_ci : tuple of float or None
        Their Clopper-Pearson intervals at ``level``.
    ratio : float or None
        ``p1 / p0``; None when ``x0 = 0`` (undefined).
    ci : tuple of float or None
        The interval of the ratio at ``level``; the upper bound is ``inf`` when ``x0 = 0``.
    level : float
    """

    x1: int
    n1: int
    x0: int
    n0: int
    p1: float | None
    p0: float | None
    p1_ci: tuple[float, float] | None
    p0_ci: tuple[float, float] | None
    ratio: float | None
    ci: tuple[float, float] | None
    level: float

    def to_dict(self) -> dict:
        d = self.__dict__.copy()
        if d["ci"] is not None:
            d["ci"] = [c if math.isfinite(c) else None for c in d["ci"]]  # JSON has no infinity
        return d


def risk_ratio(x1: int, n1: int, x0: int, n0: int, level: float = 0.95) -> RiskRatio:
    """The risk ratio of ``x1`` events in ``n1`` equipped runs to ``x0`` in ``n0`` unequipped ones."""
    if n1 < 1 or n0 < 1:
        return RiskRatio(x1, n1, x0, n0, None, None, None, None, None, None, level)
    joint = 1.0 - (1.0 - level) / 2.0  # each proportion at 97.5 % for a joint 95 % (Bonferroni)
    l1, u1 = clopper_pearson(x1, n1, joint)
    l0, u0 = clopper_pearson(x0, n0, joint)
    ratio = (x1 / n1) / (x0 / n0) if x0 else None
    ci = (l1 / u0, u1 / l0 if l0 > 0 else math.inf)
    return RiskRatio(
        x1,
        n1,
        x0,
        n0,
        x1 / n1,
        x0 / n0,
        clopper_pearson(x1, n1, level),
        clopper_pearson(x0, n0, level),
        ratio,
        ci,
        level,
    )
