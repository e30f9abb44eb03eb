r"""The log-posterior: priors, the Gaussian misfit and a noise model, composed.

:class:`LogPosterior` evaluates log p(theta | y) = log pi(theta) + log L(theta) up to a
constant for rows of theta (and of the sampled log-variances): the priors give
log pi, a :class:`~bayesart.likelihood.GaussianMisfit` the sums of squares, and a
:class:`~bayesart.likelihood.noise.NoiseModel` turns them into log L. It only
delegates.

With ``likelihood = "interpolated"`` the misfit is replaced, inside the operator's
box, by its Chebyshev interpolant for this dataset
(:func:`~bayesart.reduced.interpolant.interpolate_misfit`); it is used only when its
error at random check points is below ``INTERPOLATION_NATS`` in log-likelihood,
otherwise the run warns and evaluates the misfit exactly. Outside the box the
misfit is always exact.

:class:`SamplingCoordinates` is the same density in the coordinates the walkers
move in (log alpha for a log-uniform prior), with the Jacobian.
"""

from __future__ import annotations

import time
import warnings

import numpy as np

from ..likelihood import MODALITIES, GaussianMisfit
from ..likelihood.noise import NOISE_MODES, NoiseModel, noise_model
from ..measure.dataset import Dataset
from ..operators.protocol import ForwardOperator, HasBox, Projecting
from ..reduced.interpolant import MisfitInterpolant, interpolate_misfit
from .priors import Priors

__all__ = ["COORDINATES", "INTERPOLATION_NATS", "LIKELIHOODS", "LogPosterior",
           "SamplingCoordinates", "check_likelihood"]

LIKELIHOODS = ("exact", "interpolated")
COORDINATES = ("prior", "natural")
INTERPOLATION_NATS = 1e-6  # largest log-likelihood error of the interpolated misfit


class LogPosterior:
    """Log-posterior of rows of parameters (and log-variances with ``noise = "sample"``).

    Parameters
    ----------
    operator : ForwardOperator
    data : Dataset
    priors : Priors
        In the order of ``operator.parameters``.
    noise : {"known", "marginal", "sample"}
    likelihood : {"exact", "interpolated"}
        The reduced operator's misfit, or its checked Chebyshev interpolant (see the
        module notes).

    Attributes
    ----------
    misfit : GaussianMisfit
    noise_model : NoiseModel
    interpolant : MisfitInterpolant or None
        The interpolant in use.
    likelihood_info : dict
        What the likelihood is: ``method`` (the one in use), and with interpolation its
        ``terms``, ``error_nats`` (largest at the check points), ``build_s`` and
        ``evaluations``, or why it was not used (``message``).
    """

    def __init__(self, operator: ForwardOperator, data: Dataset, priors: Priors,
                 noise: str = "known", likelihood: str = "exact"):
        if noise not in NOISE_MODES:
            raise ValueError(f"`noise` must be one of {NOISE_MODES}, but got {noise!r}")
        check_likelihood(likelihood, operator)
        if data.model_error is not None and noise != "known":
            raise ValueError(f"the dataset's approximation-error model is whitened with its known "
                             f"noise: `noise` must be 'known', but got {noise!r}")
        self.misfit = GaussianMisfit.of(operator, data)
        self.op, self.data, self.noise = operator, data, noise
        self.priors = priors.ordered(operator.parameters)
        self.k = len(operator.parameters)
        self.n = data.n_entries
        self.active = [m for m in MODALITIES if self.n[m] > 0]
        if not self.active:
            raise ValueError("the dataset has no displacement and no velocity values")
        self.noise_model: NoiseModel = noise_model(noise, self.n, data.noise,
                                                   self.misfit.log_weights)
        self.names = tuple(operator.parameters) + self.noise_model.names
        self.calls = 0
        self.interpolant: MisfitInterpolant | None = None
        self.likelihood_info: dict = {"method": "exact"}
        if likelihood == "interpolated":
            self.interpolate()

    def interpolate(self) -> None:
        """Use the misfit's interpolant from now on, if its check passes (else warn).

        The interpolant's error at its check points is converted to log-likelihood
        units; above ``INTERPOLATION_NATS`` the misfit stays exact.
        """
        check_likelihood("interpolated", self.op)
        try:
            it = interpolate_misfit(self.op, self.data.observed, error=self.misfit.error)
        except ValueError as exc:
            self._fall_back(str(exc))
            return
        # |d loglik| per unit error of each sum; for unknown noise largest at the smallest
        # S, not at the check points: the noise model takes the smallest S seen
        w = self.noise_model.error_weights(it.minimum)[None, :]
        nats = float(np.max(np.sum(w * it.check_error, axis=1)))
        info = {"terms": list(it.degrees), "error_nats": nats, "build_s": it.build_s,
                "evaluations": it.evaluations, "check_points": len(it.check_points)}
        if not nats <= INTERPOLATION_NATS:
            self._fall_back(f"its log-likelihood error at the check points is {nats:.2g}, "
                            f"above {INTERPOLATION_NATS:g}", info)
            return
        self.interpolant = it
        self.likelihood_info = {"method": "interpolated", **info, "outside_calls": 0}

    def _fall_back(self, why: str, info: dict | None = None) -> None:
        message = f"the misfit's interpolant is not used: {why}; the misfit is exact"
        warnings.warn(message, stacklevel=4)
        self.likelihood_info = {"method": "exact", **(info or {}), "message": message}

    @property
    def ndim(self) -> int:
        """Number of sampled coordinates."""
        return len(self.names)

    def __call__(self, X) -> np.ndarray:
        """Log-posterior (up to a constant) of each row of ``X``."""
        X = np.atleast_2d(np.asarray(X, dtype=float))
        T = X[:, :self.k]
        lp = self.priors.logpdf(T)
        ok = np.isfinite(lp)
        if self.noise == "sample":
            ok &= np.all(np.isfinite(X[:, self.k:]), axis=1)
        out = np.full(len(X), -np.inf)
        if not np.any(ok):
            return out
        self.calls += int(np.sum(ok))
        if self.interpolant is not None:
            S = self.interpolant.evaluate(T[ok])
            outside = np.flatnonzero(np.isnan(S[:, 0]))
            if len(outside):  # the box's outside: exact
                S[outside] = self.misfit.sums(T[ok][outside])
                self.likelihood_info["outside_calls"] += len(outside)
        else:
            S = self.misfit.sums(T[ok])
        out[ok] = lp[ok] + self.log_likelihood(S, X[ok])
        return out

    def batched_cost(self, n: int = 1024, repeats: int = 5, seed: int = 0) -> float:
        """Median wall time per theta of the log-posterior of ``n`` prior draws in one call.

        The misfit in use (the interpolant or the exact one) with the dataset's error model;
        sampled noise coordinates are set to 0. The calls are not counted in ``calls``.
        """
        T = self.priors.sample(np.random.default_rng(seed), n)
        X = np.column_stack([T, np.zeros((n, self.ndim - self.k))])
        calls, outside = self.calls, self.likelihood_info.get("outside_calls")
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            self(X)
            times.append(time.perf_counter() - t)
        self.calls = calls
        if outside is not None:
            self.likelihood_info["outside_calls"] = outside
        return float(np.median(times)) / n

    def log_likelihood_of(self, T) -> np.ndarray:
        """Log-likelihood of each row of parameters ``T`` inside the prior's support."""
        T = np.atleast_2d(np.asarray(T, dtype=float))
        return self(T) - self.priors.logpdf(T)

    def log_likelihood(self, S: np.ndarray, X: np.ndarray) -> np.ndarray:
        """Log-likelihood of rows ``X`` whose sums of squares are ``S`` (n, 2)."""
        return self.noise_model.log_likelihood(S, X[:, self.k:])


class SamplingCoordinates:
    """The log-posterior in the coordinates the walkers move in.

    Each parameter is sampled in its prior's coordinate (``Prior.transform``: log x
    for a log-uniform or log-normal prior, where the prior is flat or normal and a
    posterior bounded below by 0 is less skewed), the log-variances as they are.
    The density carries the Jacobian: log p(u) = log p(theta(u)) + log |d theta / du|.

    Parameters
    ----------
    log_post : LogPosterior
    natural : bool
        Sample every parameter as it is (the identity transform).
    """

    def __init__(self, log_post: LogPosterior, natural: bool = False):
        self.log_post = log_post
        self.k = log_post.k
        self.transforms = log_post.priors.transforms(natural)

    def natural(self, U: np.ndarray) -> np.ndarray:
        """Rows (or a chain, ``(..., ndim)``) in the parameters' own coordinates."""
        U = np.asarray(U, dtype=float)
        flat = U.reshape(-1, U.shape[-1]).copy()
        flat[:, :self.k] = self.log_post.priors.from_sampling(flat[:, :self.k], self.transforms)
        return flat.reshape(U.shape)

    def sampling(self, X: np.ndarray) -> np.ndarray:
        """Rows in sampling coordinates (the inverse of :meth:`natural`)."""
        X = np.atleast_2d(np.asarray(X, dtype=float)).copy()
        X[:, :self.k] = self.log_post.priors.to_sampling(X[:, :self.k], self.transforms)
        return X

    def log_jacobian(self, U: np.ndarray) -> np.ndarray:
        """Log |d theta / d u| of rows (or a chain) in sampling coordinates."""
        U = np.asarray(U, dtype=float)
        flat = U.reshape(-1, U.shape[-1])
        return self.log_post.priors.log_jacobian(flat[:, :self.k],
                                                 self.transforms).reshape(U.shape[:-1])

    def __call__(self, U) -> np.ndarray:
        """Log-density (up to a constant) of each row of ``U`` in sampling coordinates."""
        U = np.atleast_2d(np.asarray(U, dtype=float))
        lp = self.log_post(self.natural(U))
        ok = np.isfinite(lp)
        lp[ok] += self.log_jacobian(U[ok])
        return lp


def check_likelihood(likelihood: str, operator: ForwardOperator) -> None:
    """Refuse an unknown ``likelihood``, or interpolation on an operator that cannot have it."""
    if likelihood not in LIKELIHOODS:
        raise ValueError(f"`likelihood` must be one of {LIKELIHOODS}, but got {likelihood!r}")
    if likelihood == "interpolated" and not (isinstance(operator, Projecting)
                                             and isinstance(operator, HasBox)):
        raise ValueError("`likelihood` = 'interpolated' needs the reduced operator (its "
                         f"batched misfit and box), but got a {type(operator).__name__}")
