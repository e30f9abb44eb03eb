"""Priors on the free parameters: uniform, log-uniform, normal, log-normal, truncated normal.

Each prior has a vectorized ``logpdf``, a ``support``, ``sample`` and
``ppf`` (quantiles), ``curvature`` (the pointwise -d^2 log pi / dx^2 at one
value, for the Laplace approximation; 0 for the flat ones) and ``information``
(the prior's Fisher information E[(d log pi / dx)^2], for the Van Trees bound).
The Van Trees inequality integrates by parts over the support, so it holds only
for a density that vanishes on the support's boundary: ``information`` is None
for the uniform, log-uniform and truncated-normal priors, whose densities do not.
A plan gives priors as tables, e.g. ``G_s = {kind = "uniform", low = 3e6, high = 1.5e7}``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import special, stats

__all__ = ["KINDS", "TRANSFORMS", "LogNormal", "LogUniform", "Normal", "Prior", "Priors",
           "TruncatedNormal", "Uniform", "prior_from_dict"]


TRANSFORMS = ("identity", "log")


class Prior:
    """One parameter's prior; subclasses give ``_support``, ``_logpdf``, ``_ppf``, ``_curvature``.

    ``transform`` names the coordinate in which the prior is flat or normal and the
    sampler works: ``"log"`` for the log-uniform and log-normal priors (in log x the
    log-uniform prior is uniform), ``"identity"`` otherwise.
    """

    kind: str = ""
    transform: str = "identity"

    @property
    def support(self) -> tuple[float, float]:
        """Smallest and largest value with positive density (may be infinite)."""
        return self._support()

    def logpdf(self, x) -> np.ndarray:
        """Log-density at ``x`` (-inf outside the support)."""
        return self._logpdf(np.asarray(x, dtype=float))

    def ppf(self, q) -> np.ndarray:
        """Quantiles at probabilities ``q``."""
        return self._ppf(np.asarray(q, dtype=float))

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` independent draws."""
        return self.ppf(rng.uniform(size=n))

    def from_score(self, z) -> np.ndarray:
        """The value whose prior probability below is Phi(z) (z a normal score), F^-1(Phi(z)).

        Taken from the nearer tail, so that a score far out on either side keeps its
        digits (exact for the normal and log-normal priors).
        """
        z = np.asarray(z, dtype=float)
        upper = self._ppf(-special.ndtr(-z) + 1.0)  # 1 - Phi(-z): bounded priors lose no digits
        return np.clip(np.where(z <= 0, self._ppf(special.ndtr(z)), upper), *self.support)

    def curvature(self, x: float) -> float:
        """-d^2 log pi / dx^2 at ``x`` (0 for flat priors), a pointwise value."""
        return self._curvature(float(x))

    @property
    def information(self) -> float | None:
        """E[(d log pi / dx)^2] under the prior, or None where the Van Trees bound fails.

        None when the density does not vanish on the boundary of its support (the
        Van Trees inequality needs it).
        """
        return self._information()

    def _information(self) -> float | None:
        return None

    def contains(self, x) -> np.ndarray:
        """True where ``x`` is finite and inside the support."""
        lo, hi = self.support
        x = np.asarray(x, dtype=float)
        return (x >= lo) & (x <= hi) & np.isfinite(x)

    def as_dict(self) -> dict:
        """The plan table of this prior."""
        return {"kind": self.kind, **{k: float(v) for k, v in vars(self).items()}}

    def _curvature(self, x: float) -> float:
        return 0.0


def _check(name: str, cond: bool, what: str, got) -> None:
    if not cond:
        raise ValueError(f"prior of {name}: {what}, but got {got}")


@dataclass(frozen=True)
class Uniform(Prior):
    """Uniform on [low, high]."""

    low: float
    high: float
    kind = "uniform"

    def __post_init__(self):
        _check("uniform", math.isfinite(self.low) and math.isfinite(self.high)
               and self.low < self.high, "needs finite low < high", (self.low, self.high))

    def _support(self):
        return (self.low, self.high)

    def _logpdf(self, x):
        x = np.asarray(x, dtype=float)
        return np.where(self.contains(x), -math.log(self.high - self.low), -np.inf)

    def _ppf(self, q):
        return self.low + np.asarray(q) * (self.high - self.low)


@dataclass(frozen=True)
class LogUniform(Prior):
    """Density proportional to 1/x on [low, high], 0 < low < high."""

    low: float
    high: float
    kind = "log-uniform"
    transform = "log"

    def __post_init__(self):
        _check("log-uniform", math.isfinite(self.high) and 0 < self.low < self.high,
               "needs 0 < low < high < inf", (self.low, self.high))

    def _support(self):
        return (self.low, self.high)

    def _logpdf(self, x):
        x = np.asarray(x, dtype=float)
        inside = self.contains(x)
        with np.errstate(divide="ignore", invalid="ignore"):
            v = -np.log(np.where(inside, x, 1.0)) - math.log(math.log(self.high / self.low))
        return np.where(inside, v, -np.inf)

    def _ppf(self, q):
        return self.low * (self.high / self.low) ** np.asarray(q)

    def _curvature(self, x):
        return -1.0 / x**2  # log pi = -log x: d2/dx2 = 1/x^2, so -d2 = -1/x^2


@dataclass(frozen=True)
class Normal(Prior):
    """Normal(mean, sd)."""

    mean: float
    sd: float
    kind = "normal"

    def __post_init__(self):
        _check("normal", math.isfinite(self.mean) and math.isfinite(self.sd) and self.sd > 0,
               "needs a finite mean and sd > 0", (self.mean, self.sd))

    def _support(self):
        return (-math.inf, math.inf)

    def _logpdf(self, x):
        z = (np.asarray(x, dtype=float) - self.mean) / self.sd
        return -0.5 * z**2 - math.log(self.sd * math.sqrt(2 * math.pi))

    def _ppf(self, q):
        return self.mean + self.sd * special.ndtri(np.asarray(q))

    def from_score(self, z) -> np.ndarray:  # noqa: D102 (the base class's)
        return self.mean + self.sd * np.asarray(z, dtype=float)

    def _curvature(self, x):
        return 1.0 / self.sd**2

    def _information(self):
        return 1.0 / self.sd**2


@dataclass(frozen=True)
class LogNormal(Prior):
    """log x ~ Normal(mu, sigma)."""

    mu: float
    sigma: float
    kind = "log-normal"
    transform = "log"

    def __post_init__(self):
        _check("log-normal", math.isfinite(self.mu) and math.isfinite(self.sigma)
               and self.sigma > 0, "needs a finite mu and sigma > 0", (self.mu, self.sigma))

    def _support(self):
        return (0.0, math.inf)

    def _logpdf(self, x):
        x = np.asarray(x, dtype=float)
        pos = x > 0
        lx = np.log(np.where(pos, x, 1.0))
        v = -0.5 * ((lx - self.mu) / self.sigma) ** 2 - lx - math.log(
            self.sigma * math.sqrt(2 * math.pi))
        return np.where(pos & np.isfinite(x), v, -np.inf)

    def _ppf(self, q):
        return np.exp(self.mu + self.sigma * special.ndtri(np.asarray(q)))

    def from_score(self, z) -> np.ndarray:  # noqa: D102 (the base class's)
        return np.exp(self.mu + self.sigma * np.asarray(z, dtype=float))

    def _curvature(self, x):
        # log pi = -(log x - mu)^2 / (2 sigma^2) - log x + const
        return (1 - math.log(x) + self.mu) / (self.sigma**2 * x**2) - 1 / x**2

    def _information(self):
        # d log pi / dx = -(1 + z / sigma) / x with log x = mu + sigma z, z ~ N(0, 1):
        # E[x^-2 (1 + z / sigma)^2] = exp(2 sigma^2 - 2 mu) (1 + 1 / sigma^2)
        return math.exp(2 * self.sigma**2 - 2 * self.mu) * (1 + 1 / self.sigma**2)


@dataclass(frozen=True)
class TruncatedNormal(Prior):
    """Normal(mean, sd) restricted to [low, high]."""

    mean: float
    sd: float
    low: float
    high: float
    kind = "truncated-normal"

    def __post_init__(self):
        _check("truncated-normal", all(math.isfinite(v) for v in (self.mean, self.sd))
               and self.sd > 0 and self.low < self.high, "needs a finite mean, sd > 0 and "
               "low < high", (self.mean, self.sd, self.low, self.high))
        mass = self._dist.cdf(self.high) - self._dist.cdf(self.low)
        _check("truncated-normal", mass > 1e-300, "has no mass on [low, high]",
               (self.low, self.high))

    @property
    def _dist(self):
        return stats.norm(self.mean, self.sd)

    def _support(self):
        return (self.low, self.high)

    def _logpdf(self, x):
        a, b = (self.low - self.mean) / self.sd, (self.high - self.mean) / self.sd
        v = stats.truncnorm.logpdf(np.asarray(x, dtype=float), a, b, self.mean, self.sd)
        return np.where(self.contains(x), v, -np.inf)

    def _ppf(self, q):
        a, b = (self.low - self.mean) / self.sd, (self.high - self.mean) / self.sd
        return stats.truncnorm.ppf(np.asarray(q), a, b, self.mean, self.sd)

    def _curvature(self, x):
        return 1.0 / self.sd**2


KINDS = {"uniform": (Uniform, ("low", "high")), "log-uniform": (LogUniform, ("low", "high")),
         "normal": (Normal, ("mean", "sd")), "log-normal": (LogNormal, ("mu", "sigma")),
         "truncated-normal": (TruncatedNormal, ("mean", "sd", "low", "high"))}


def prior_from_dict(name: str, spec: Mapping) -> Prior:
    """A prior from a plan table ``{kind = ..., <its numbers>}``; errors name the key."""
    if not isinstance(spec, Mapping):
        raise ValueError(f"prior `{name}` must be a table with `kind`, but got {spec!r}")
    kind = spec.get("kind")
    if not isinstance(kind, str) or kind not in KINDS:
        raise ValueError(f"prior `{name}.kind` must be one of {tuple(KINDS)}, but got {kind!r}")
    cls, keys = KINDS[kind]
    extra = sorted(set(spec) - {"kind", *keys})
    if extra:
        raise ValueError(f"prior `{name}` ({kind}) has unknown key `{extra[0]}`; allowed: "
                         f"{', '.join(keys)}")
    values = {}
    for k in keys:
        if k not in spec:
            raise ValueError(f"prior `{name}` ({kind}) needs `{k}`")
        v = spec[k]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ValueError(f"prior `{name}.{k}` must be a finite number, but got {v!r}")
        values[k] = float(v)
    try:
        return cls(**values)
    except ValueError as exc:
        raise ValueError(f"prior `{name}`: {str(exc).split(': ', 1)[-1]}") from None


class Priors:
    """Independent priors of the free parameters, in order.

    Parameters
    ----------
    priors : mapping of str to Prior (or to a plan table)
    """

    def __init__(self, priors: Mapping[str, Prior | Mapping]):
        if not priors:
            raise ValueError("`priors` must give at least one parameter")
        self.priors = {k: (v if isinstance(v, Prior) else prior_from_dict(k, v))
                       for k, v in priors.items()}
        self.parameters = tuple(self.priors)

    def __getitem__(self, name: str) -> Prior:
        return self.priors[name]

    def ordered(self, parameters: Sequence[str]) -> Priors:
        """The priors in the order of ``parameters`` (an operator's); errors name a missing one."""
        missing = [p for p in parameters if p not in self.priors]
        extra = [p for p in self.priors if p not in parameters]
        if missing or extra:
            raise ValueError(f"priors are given for {self.parameters}, but the free parameters "
                             f"are {tuple(parameters)}")
        return Priors({p: self.priors[p] for p in parameters})

    def logpdf(self, T) -> np.ndarray:
        """Sum of the log-densities for each row of ``T`` (-inf outside the support)."""
        T = np.atleast_2d(np.asarray(T, dtype=float))
        return sum(self.priors[p].logpdf(T[:, i]) for i, p in enumerate(self.parameters))

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` draws, shape (n, k)."""
        return np.column_stack([self.priors[p].sample(rng, n) for p in self.parameters])

    def box(self, mass: float = 1e-3) -> dict[str, tuple[float, float]]:
        """Bounds of each parameter: the support, or central quantiles where it is infinite."""
        out = {}
        for p, pr in self.priors.items():
            lo, hi = pr.support
            qlo, qhi = (float(v) for v in pr.ppf(np.array([mass / 2, 1 - mass / 2])))
            out[p] = (lo if math.isfinite(lo) else qlo, hi if math.isfinite(hi) else qhi)
        return out

    def curvature(self, theta) -> np.ndarray:
        """Diagonal matrix of -d^2 log pi at ``theta`` (independent priors)."""
        return np.diag([self.priors[p].curvature(float(t))
                        for p, t in zip(self.parameters, np.atleast_1d(theta), strict=True)])

    def information(self) -> np.ndarray:
        """Diagonal matrix of the priors' Fisher information, for the Van Trees bound.

        Raises a ValueError naming the first prior whose density does not vanish on
        the boundary of its support (uniform, log-uniform, truncated normal): the
        Van Trees inequality does not hold for it.
        """
        out = []
        for p, pr in self.priors.items():
            v = pr.information
            if v is None:
                raise ValueError(
                    f"the Van Trees bound needs a prior density that vanishes on the boundary "
                    f"of its support, but the prior of `{p}` is {pr.kind} on {pr.support}, "
                    "whose density does not; give it a normal or log-normal prior for the "
                    "bound, or compare with the Cramér-Rao bound at a point")
            out.append(v)
        return np.diag(out)

    # --- sampling coordinates -----------------------------------------------------
    def transforms(self, natural: bool = False) -> tuple[str, ...]:
        """Each parameter's sampling coordinate (all ``"identity"`` when ``natural``)."""
        return tuple("identity" if natural else self.priors[p].transform
                     for p in self.parameters)

    def to_sampling(self, T, transforms: tuple[str, ...] | None = None) -> np.ndarray:
        """Rows of parameter values in sampling coordinates (log x for the log priors)."""
        T = np.array(np.atleast_2d(T), dtype=float)
        for i, t in enumerate(transforms or self.transforms()):
            if t == "log":
                with np.errstate(divide="ignore", invalid="ignore"):
                    T[:, i] = np.log(T[:, i])
        return T

    def from_sampling(self, U, transforms: tuple[str, ...] | None = None) -> np.ndarray:
        """Parameter values of rows in sampling coordinates (the inverse of :meth:`to_sampling`)."""
        U = np.array(np.atleast_2d(U), dtype=float)
        for i, t in enumerate(transforms or self.transforms()):
            if t == "log":
                with np.errstate(over="ignore"):
                    U[:, i] = np.exp(U[:, i])
        return U

    def log_jacobian(self, U, transforms: tuple[str, ...] | None = None) -> np.ndarray:
        """Log |d theta / d u| of each row in sampling coordinates (the density's factor)."""
        U = np.atleast_2d(np.asarray(U, dtype=float))
        out = np.zeros(len(U))
        for i, t in enumerate(transforms or self.transforms()):
            if t == "log":  # theta = exp(u): d theta / du = exp(u)
                out += U[:, i]
        return out

    def check_start(self, x) -> None:
        """A clear error when ``x`` lies outside the support."""
        for p, v in zip(self.parameters, np.atleast_1d(x), strict=True):
            if not bool(self.priors[p].contains(v)):
                raise ValueError(f"the starting point {p} = {v} is outside its prior's support "
                                 f"{self.priors[p].support}")

    def as_dict(self) -> dict:
        """The plan tables of all priors."""
        return {p: pr.as_dict() for p, pr in self.priors.items()}
