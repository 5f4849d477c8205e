"""The distributions of the encounter model, each sampled from one uniform number by its inverse CDF.

Every field of an encounter is drawn from exactly one uniform ``u`` in [0, 1) (see
:mod:`.sampler`), mapped through the inverse of the field's cumulative distribution. With a
counter-based seed the uniform stream is the same on every machine (PCG64 with NumPy's
``SeedSequence``, both fixed by NEP 19), and the inverse CDFs here are plain arithmetic and the
standard library's ``statistics.NormalDist``, so the values are too; no NumPy distribution method
(whose algorithms may change between versions) is used.

A distribution is written in a model file as a table, for example::

    time_to_cpa = { distribution = "uniform", low = 30.0, high = 50.0 }
    vertical_rate = { distribution = "normal", mean = 0.0, std = 1.5, low = -5.0, high = 5.0 }
    intruder_count = { distribution = "integer", low = 2, high = 3 }
    geometry_class = { distribution = "choice", options = ["head_on", "crossing"], weights = [1, 3] }
    manoeuvre_probability = 0.1          # a plain number: a constant

``symmetric = true`` (uniform, normal, constant) gives the value a random sign: the magnitude
is drawn from ``2u mod 1`` and the sign is minus when ``u >= 0.5``, so it still takes one uniform.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist
from typing import Any

_STD_NORMAL = NormalDist()
#: The kinds a model file may name, and the keys each takes (besides ``distribution``).
KINDS = {
    "uniform": ({"low", "high"}, {"symmetric"}),
    "normal": ({"mean", "std"}, {"low", "high", "symmetric"}),
    "integer": ({"low", "high"}, set()),
    "choice": ({"options"}, {"weights"}),
    "constant": ({"value"}, {"symmetric"}),
}


class ModelError(ValueError):
    """An encounter model (file or field) is invalid; the message names the file, the field, the value and the rule."""


def _signed(u: float, symmetric: bool) -> tuple[float, float]:
    """The uniform for the magnitude and the sign (+1 or -1)."""
    if not symmetric:
        return u, 1.0
    return (2.0 * u) % 1.0, (-1.0 if u >= 0.5 else 1.0)


@dataclass(frozen=True)
class Uniform:
    """Uniform on [low, high) (optionally with a random sign)."""

    low: float
    high: float
    symmetric: bool = False

    def value(self, u: float) -> float:
        """The value for the uniform ``u`` in [0, 1)."""
        m, s = _signed(u, self.symmetric)
        return s * (self.low + m * (self.high - self.low))

    def to_toml(self) -> dict:
        return {"distribution": "uniform", "low": self.low, "high": self.high, "symmetric": self.symmetric}


@dataclass(frozen=True)
class Normal:
    """Normal with mean and standard deviation, truncated to [low, high] (optionally with a random sign)."""

    mean: float
    std: float
    low: float = -math.inf
    high: float = math.inf
    symmetric: bool = False

    def value(self, u: float) -> float:
        """The value for the uniform ``u`` in [0, 1): the inverse CDF of the truncated normal."""
        m, s = _signed(u, self.symmetric)
        a = _STD_NORMAL.cdf((self.low - self.mean) / self.std) if math.isfinite(self.low) else 0.0
        b = _STD_NORMAL.cdf((self.high - self.mean) / self.std) if math.isfinite(self.high) else 1.0
        p = min(max(a + m * (b - a), 1e-15), 1.0 - 1e-15)
        x = self.mean + self.std * _STD_NORMAL.inv_cdf(p)
        return s * min(max(x, self.low), self.high)

    def to_toml(self) -> dict:
        d = {"distribution": "normal", "mean": self.mean, "std": self.std, "symmetric": self.symmetric}
        d.update({k: getattr(self, k) for k in ("low", "high") if math.isfinite(getattr(self, k))})
        return d


@dataclass(frozen=True)
class Integer:
    """Uniform on the integers low .. high, both included."""

    low: int
    high: int

    def value(self, u: float) -> int:
        """The value for the uniform ``u`` in [0, 1)."""
        return min(self.low + int(u * (self.high - self.low + 1)), self.high)

    def to_toml(self) -> dict:
        return {"distribution": "integer", "low": self.low, "high": self.high}


@dataclass(frozen=True)
class Choice:
    """One of ``options`` with probabilities proportional to ``weights``."""

    options: tuple[str, ...]
    weights: tuple[float, ...]

    def probabilities(self) -> tuple[float, ...]:
        total = sum(self.weights)
        return tuple(w / total for w in self.weights)

    def value(self, u: float) -> str:
        """The option whose cumulative-probability interval holds ``u``."""
        acc = 0.0
        for option, p in zip(self.options, self.probabilities()):
            acc += p
            if u < acc:
                return option
        return next(o for o, w in zip(reversed(self.options), reversed(self.weights)) if w > 0)

    def to_toml(self) -> dict:
        return {"distribution": "choice", "options": list(self.options), "weights": list(self.weights)}


@dataclass(frozen=True)
class Constant:
    """Always ``value`` (optionally with a random sign)."""

    value_: float
    symmetric: bool = False

    def value(self, u: float) -> float:
        return _signed(u, self.symmetric)[1] * self.value_

    def to_toml(self) -> dict:
        return {"distribution": "constant", "value": self.value_, "symmetric": self.symmetric}


Distribution = Uniform | Normal | Integer | Choice | Constant


def _number(where: str, key: str, v: Any, integer: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
        raise ModelError(
            f"{where}{'.' + key if key else ''} = {v!r}: must be {'an integer' if integer else 'a number'}"
        )
    if not math.isfinite(float(v)):
        raise ModelError(f"{where}{'.' + key if key else ''} = {v!r}: must be finite")
    return int(v) if integer else float(v)


def parse_distribution(value: Any, where: str, lo: float, hi: float, options: tuple[str, ...] = ()) -> Distribution:
    """A distribution from its model-file form (a table, or a plain number for a constant).

    Parameters
    ----------
    value : Any
        The parsed TOML value.
    where : str
        ``<file>: field '<name>'`` for the messages.
    lo, hi : float
        The range every value of the field must lie in (checked on the distribution's bounds).
    options : tuple of str
        For a categorical field: the allowed options (then only ``choice`` or a string is allowed).

    Raises
    ------
    ModelError
        Unknown kind or key, a missing key, a bound outside ``[lo, hi]``, ``low > high``,
        ``std <= 0``, an unknown option, negative weights or weights summing to 0.
    """
    if options:
        if isinstance(value, str):
            value = {"distribution": "choice", "options": [value], "weights": [1.0]}
        if not isinstance(value, dict) or value.get("distribution") != "choice":
            raise ModelError(
                f"{where} = {value!r}: must be one of {list(options)} or a table with distribution = 'choice'"
            )
    elif not isinstance(value, dict):
        return Constant(_check_range(where, "value", _number(where, "", value), lo, hi))
    kind = value.get("distribution")
    if kind not in KINDS:
        raise ModelError(f"{where}.distribution = {kind!r}: must be one of {sorted(KINDS)}")
    required, optional = KINDS[kind]
    for k in value:
        if k != "distribution" and k not in required | optional:
            raise ModelError(
                f"{where}.{k}: unknown key for a {kind} distribution; allowed: {sorted(required | optional)}"
            )
    for k in sorted(required - set(value)):
        raise ModelError(f"{where}.{k} is missing (required for a {kind} distribution)")
    symmetric = value.get("symmetric", False)
    if not isinstance(symmetric, bool):
        raise ModelError(f"{where}.symmetric = {symmetric!r}: must be true or false")
    if kind == "choice":
        opts = value["options"]
        if not isinstance(opts, list) or not opts or not all(isinstance(o, str) for o in opts):
            raise ModelError(f"{where}.options = {opts!r}: must be a non-empty list of names")
        bad = [o for o in opts if o not in options]
        if bad or len(set(opts)) != len(opts):
            raise ModelError(f"{where}.options = {opts!r}: must be distinct names among {list(options)}")
        weights = value.get("weights", [1.0] * len(opts))
        if not isinstance(weights, list) or len(weights) != len(opts):
            raise ModelError(f"{where}.weights = {weights!r}: must be a list of {len(opts)} numbers (one per option)")
        w = [_number(where, f"weights[{i}]", x) for i, x in enumerate(weights)]
        if any(x < 0 for x in w) or sum(w) <= 0:
            raise ModelError(f"{where}.weights = {weights!r}: must be >= 0 with a positive sum")
        return Choice(tuple(opts), tuple(w))
    if kind == "constant":
        return Constant(_check_range(where, "value", _number(where, "value", value["value"]), lo, hi), symmetric)
    if kind == "integer":
        a, b = (_number(where, k, value[k], integer=True) for k in ("low", "high"))
    else:
        a = _number(where, "low", value.get("low", -math.inf)) if "low" in value else -math.inf
        b = _number(where, "high", value.get("high", math.inf)) if "high" in value else math.inf
    if kind == "normal":
        mean, std = _number(where, "mean", value["mean"]), _number(where, "std", value["std"])
        if std <= 0:
            raise ModelError(f"{where}.std = {std!r}: must be > 0")
        a, b = max(a, lo), min(b, hi)  # the field's own range truncates an open normal
    if a > b:
        raise ModelError(f"{where}: low = {a!r} > high = {b!r}")
    _check_range(where, "low", a, lo, hi)
    _check_range(where, "high", b, lo, hi)
    if symmetric:
        _check_range(where, "low", -b, lo, hi)
    if kind == "uniform":
        return Uniform(a, b, symmetric)
    if kind == "integer":
        return Integer(int(a), int(b))
    return Normal(mean, std, a, b, symmetric)


def _check_range(where: str, key: str, x: float, lo: float, hi: float) -> float:
    if not lo <= x <= hi:
        raise ModelError(f"{where}{'.' + key if key else ''} = {x!r}: must be within [{lo:g}, {hi:g}]")
    return x
