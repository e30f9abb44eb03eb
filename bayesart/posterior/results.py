"""The sampled posterior: summaries by ArviZ, intervals, netCDF, plots, the Laplace approximation."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["Laplace", "Posterior", "laplace"]

RHAT_MAX = 1.01
ESS_MIN = 400


@dataclass
class Posterior:
    """Draws of the posterior after burn-in, with what the run did.

    Attributes
    ----------
    chain : ndarray, shape (steps, walkers, ndim)
    log_prob : ndarray, shape (steps, walkers)
    names : tuple of str
        Sampled coordinates (the free parameters, then any log-variances).
    parameters : tuple of str
        The free parameters.
    run : dict
        Steps, walkers, burn-in, autocorrelation times, stopping reason and
        message, acceptance, wall time, likelihood calls, start.
    truth : dict or None
    priors : Priors or None
    """

    chain: np.ndarray
    log_prob: np.ndarray
    names: tuple[str, ...]
    parameters: tuple[str, ...]
    run: dict = field(default_factory=dict)
    truth: dict | None = None
    priors: object = None

    # --- plain summaries -----------------------------------------------------------
    @property
    def draws(self) -> np.ndarray:
        """All draws, shape (steps * walkers, ndim)."""
        return self.chain.reshape(-1, self.chain.shape[-1])

    def _index(self, name: str) -> int:
        if name not in self.names:
            raise ValueError(f"unknown parameter {name!r}; the posterior has {self.names}")
        return self.names.index(name)

    @property
    def mean(self) -> dict[str, float]:
        """Posterior mean of each coordinate."""
        return dict(zip(self.names, self.draws.mean(axis=0).tolist(), strict=True))

    @property
    def sd(self) -> dict[str, float]:
        """Posterior standard deviation of each coordinate."""
        return dict(zip(self.names, self.draws.std(axis=0, ddof=1).tolist(), strict=True))

    @property
    def map(self) -> dict[str, float]:
        """The draw of highest posterior density (maximum a posteriori among the draws)."""
        i = np.unravel_index(np.argmax(self.log_prob), self.log_prob.shape)
        return dict(zip(self.names, self.chain[i].tolist(), strict=True))

    def interval(self, prob: float = 0.95, kind: str = "hdi") -> dict[str, tuple[float, float]]:
        """Credible interval of each coordinate: highest density (``"hdi"``) or equal-tailed."""
        if not 0 < prob < 1:
            raise ValueError(f"`prob` must be in (0, 1), but got {prob}")
        if kind not in ("hdi", "eti"):
            raise ValueError(f"`kind` must be 'hdi' or 'eti', but got {kind!r}")
        import arviz as az

        fn = az.hdi if kind == "hdi" else az.eti
        res = _node(fn(self.to_datatree(), prob=prob))
        return {n: tuple(float(v) for v in res[n].values) for n in self.names}

    # --- ArviZ ---------------------------------------------------------------------
    def to_datatree(self):
        """ArviZ DataTree with the walkers as chains (``posterior`` and ``sample_stats``)."""
        import arviz as az

        post = {n: self.chain[:, :, i].T for i, n in enumerate(self.names)}  # (chain, draw)
        return az.from_dict({"posterior": post,
                             "sample_stats": {"lp": self.log_prob.T}})

    def summary(self, prob: float = 0.95):
        """ArviZ summary table: mean, sd, HDI, ess_bulk, ess_tail, r_hat, mcse (unrounded)."""
        import arviz as az

        return az.summary(self.to_datatree(), ci_kind="hdi", ci_prob=prob, round_to="none")

    def diagnostics(self, warn: bool = True) -> dict[str, dict[str, float]]:
        """``r_hat``, ``ess_bulk`` and ``ess_tail`` per coordinate; warns below the targets."""
        import arviz as az

        dt = self.to_datatree()
        out = {"r_hat": {}, "ess_bulk": {}, "ess_tail": {}}
        rhat, bulk, tail = (_node(az.rhat(dt)), _node(az.ess(dt, method="bulk")),
                            _node(az.ess(dt, method="tail")))
        for n in self.names:
            out["r_hat"][n] = float(rhat[n].values)
            out["ess_bulk"][n] = float(bulk[n].values)
            out["ess_tail"][n] = float(tail[n].values)
        if warn:
            bad = [n for n in self.names if not (out["r_hat"][n] <= RHAT_MAX
                                                 and out["ess_bulk"][n] >= ESS_MIN)]
            if bad:
                warnings.warn("posterior not converged for " + ", ".join(
                    f"{n} (r_hat {out['r_hat'][n]:.3f}, ess_bulk {out['ess_bulk'][n]:.0f})"
                    for n in bad) + f"; targets r_hat <= {RHAT_MAX}, ess_bulk >= {ESS_MIN}",
                    stacklevel=2)
        return out

    def to_netcdf(self, path: str | Path) -> Path:
        """Write the DataTree to ``path`` (netCDF, through a temporary file and a rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        self.to_datatree().to_netcdf(tmp, engine="h5netcdf")
        tmp.replace(path)
        return path

    # --- plots ---------------------------------------------------------------------
    def plot(self, out: str | Path, marks: dict[str, dict[str, float]] | None = None,
             crlb: np.ndarray | None = None, center: np.ndarray | None = None) -> list[Path]:
        """Trace, pair and marginal plots as PNG in ``out``.

        ``marks`` maps a label (e.g. "LS", "MLE") to parameter values drawn on the
        marginals and the pair plot, with the posterior mean and the truth;
        ``crlb`` (k x k, about ``center``) adds the Cramér-Rao 95 % ellipse.
        """
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        paths = []
        k = len(self.names)
        fig, axes = plt.subplots(k, 1, figsize=(7, 1.8 * k), squeeze=False, sharex=True)
        for i, n in enumerate(self.names):
            ax = axes[i, 0]
            ax.plot(self.chain[:, :, i], lw=0.3, alpha=0.4)
            ax.set_ylabel(n)
        axes[-1, 0].set_xlabel("step after burn-in")
        fig.tight_layout()
        paths.append(_save(fig, out / "trace.png"))
        all_marks = dict(marks or {})
        all_marks["posterior mean"] = self.mean
        if self.truth:
            all_marks["truth"] = self.truth
        colors = dict(zip(all_marks, plt.rcParams["axes.prop_cycle"].by_key()["color"],
                          strict=False))
        fig, axes = plt.subplots(1, k, figsize=(3.4 * k, 3), squeeze=False)
        for i, n in enumerate(self.names):
            ax = axes[0, i]
            ax.hist(self.draws[:, i], bins=60, density=True, color="0.75")
            for label, vals in all_marks.items():
                if n in vals:
                    ax.axvline(vals[n], color=colors[label], label=label, lw=1.3)
            ax.set_xlabel(n)
        axes[0, 0].legend(fontsize=7)
        fig.tight_layout()
        paths.append(_save(fig, out / "marginals.png"))
        if len(self.parameters) >= 2:
            i, j = self._index(self.parameters[0]), self._index(self.parameters[1])
            fig, ax = plt.subplots(figsize=(4.6, 4.2))
            d = self.draws
            ax.plot(d[:, i], d[:, j], ",", color="0.5", alpha=0.3)
            for label, vals in all_marks.items():
                if self.parameters[0] in vals and self.parameters[1] in vals:
                    ax.plot(vals[self.parameters[0]], vals[self.parameters[1]], "o",
                            color=colors[label], label=label)
            if crlb is not None and center is not None:
                ev, vec = np.linalg.eigh(np.asarray(crlb)[:2, :2])
                t = np.linspace(0, 2 * math.pi, 200)
                r = math.sqrt(5.991)  # 95 % of a chi-square with 2 degrees of freedom
                e = (vec @ (np.sqrt(np.maximum(ev, 0))[:, None] * np.array([np.cos(t),
                                                                            np.sin(t)]))) * r
                ax.plot(center[0] + e[0], center[1] + e[1], "k--", lw=1,
                        label="Cramér-Rao 95 %")
            ax.set_xlabel(self.parameters[0])
            ax.set_ylabel(self.parameters[1])
            ax.legend(fontsize=7)
            fig.tight_layout()
            paths.append(_save(fig, out / "pair.png"))
        return paths


def _node(result):
    """The posterior group of an ArviZ result (a DataTree or its ``posterior`` child)."""
    children = getattr(result, "children", {})
    return result["posterior"] if "posterior" in children else result


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path


@dataclass(frozen=True)
class Laplace:
    """Gaussian approximation of the posterior at its mode, in the sampling coordinates.

    The Gaussian is of u, each parameter in its prior's coordinate (log alpha for a
    log-uniform prior, see :class:`~bayesart.posterior.sampler.SamplingCoordinates`),
    where the prior is flat or normal and the posterior closest to a Gaussian; in a
    log coordinate it implies a log-normal distribution of the parameter.

    Attributes
    ----------
    mode : ndarray
        The mode of the posterior density of u, in the parameters' units.
    cov : ndarray
        Covariance of u: the inverse of the Hessian of -log p(u | data) at the mode
        (central differences, steps a twentieth of the Fisher-information sd).
    parameters : tuple of str
    transforms : tuple of str
        Each parameter's coordinate (``"identity"`` or ``"log"``).
    noise : dict
        The noise variances used for the mode and the curvature alike.
    """

    mode: np.ndarray
    cov: np.ndarray
    parameters: tuple[str, ...]
    transforms: tuple[str, ...] = ()
    noise: dict = field(default_factory=dict)

    def _logs(self) -> np.ndarray:
        t = self.transforms or ("identity",) * len(self.parameters)
        return np.array([x == "log" for x in t])

    @property
    def mode_sampling(self) -> np.ndarray:
        """The mode in sampling coordinates (log of the log parameters)."""
        return np.where(self._logs(), np.log(np.abs(self.mode)), self.mode)

    @property
    def sd_sampling(self) -> np.ndarray:
        """Standard deviations in sampling coordinates."""
        return np.sqrt(np.diag(self.cov))

    @property
    def sd(self) -> np.ndarray:
        """Standard deviations of the parameters themselves (log-normal where u is a log)."""
        s = self.sd_sampling.copy()
        logs = self._logs()
        # log-normal of median exp(u): sd = exp(u) sqrt(exp(s^2) - 1) exp(s^2 / 2)
        s[logs] = self.mode[logs] * np.sqrt(np.expm1(s[logs] ** 2)) * np.exp(s[logs] ** 2 / 2)
        return s

    def compare(self, posterior: Posterior) -> dict[str, dict[str, float]]:
        """Differences to the sampled posterior, in the sampling coordinates.

        ``mean_difference_in_sd``: (posterior mean - mode) over the posterior sd;
        ``sd_ratio``: Laplace sd over posterior sd; ``sd_ratio_natural``: the same of
        the parameters themselves.
        """
        out = {}
        logs = self._logs()
        for i, p in enumerate(self.parameters):
            x = posterior.draws[:, posterior.names.index(p)]
            u = np.log(x) if logs[i] else x
            sd = float(np.std(u, ddof=1))
            out[p] = {"mean_difference_in_sd": float((np.mean(u) - self.mode_sampling[i]) / sd),
                      "sd_ratio": float(self.sd_sampling[i] / sd),
                      "sd_ratio_natural": float(self.sd[i] / posterior.sd[p])}
        return out


def laplace(operator, data, priors, noise: dict[str, float] | None = None,
            start=None, coordinates: str = "prior") -> Laplace:
    """Laplace approximation in the sampling coordinates: the mode, and the inverse Hessian.

    Parameters
    ----------
    operator : forward operator
    data : Dataset
    priors : Priors or mapping
    noise : dict, optional
        Noise variances, used both to find the mode and for the curvature. By
        default the dataset's; when those are unknown (not positive), the variances
        the maximum-likelihood estimate finds.
    start : array_like, optional
        Where the mode search starts (by default a least-squares estimate).
    coordinates : {"prior", "natural"}
        Approximate in each prior's own coordinate (log alpha for a log-uniform
        prior; the default, as the sampler moves) or in the parameters as they are.

    Returns
    -------
    Laplace

    Raises
    ------
    ValueError
        When the mode lies on the prior's bound, or the curvature scaled to unit
        diagonal is not positive definite there.
    """
    import scipy.optimize as so

    from ..estimation import Dataset, cramer_rao, estimate
    from ..estimation.crlb import SINGULAR_COND
    from .priors import Priors
    from .sampler import COORDINATES, LogPosterior, SamplingCoordinates

    if coordinates not in COORDINATES:
        raise ValueError(f"`coordinates` must be one of {COORDINATES}, but got {coordinates!r}")
    if not isinstance(priors, Priors):
        priors = Priors(priors)
    priors = priors.ordered(operator.parameters)
    active = [m for m, n in data.n_entries.items() if n > 0]
    if noise is None:
        noise = dict(data.noise)
        if not all(noise.get(m, math.nan) > 0 for m in active):  # unknown: the MLE's
            noise = dict(estimate(operator, data, method="mle", box=priors.box()).noise)
    noise = {m: float(v) for m, v in noise.items()}
    bad = [m for m in active if not (noise.get(m, math.nan) > 0)]
    if bad:
        raise ValueError(f"`noise[{bad[0]!r}]` must be a positive variance for the Laplace "
                         f"approximation, but got {noise.get(bad[0])}")
    known = Dataset(data.measurements, noise, truth=data.truth)
    coords = SamplingCoordinates(LogPosterior(operator, known, priors, "known"),
                                 natural=coordinates == "natural")
    box = priors.box()
    names = operator.parameters
    lo = coords.sampling(np.array([[box[p][0] for p in names]]))[0]
    hi = coords.sampling(np.array([[box[p][1] for p in names]]))[0]
    scale = hi - lo
    if start is None:
        start = estimate(operator, known, method="ls-trust-region", box=box).x
    u0 = coords.sampling(np.asarray(start, dtype=float)[None, :])[0]
    res = so.minimize(lambda s: -float(coords(lo + s * scale)[0]),
                      np.clip((u0 - lo) / scale, 0, 1), method="Nelder-Mead",
                      bounds=[(0, 1)] * len(u0), options={"xatol": 1e-10, "fatol": 1e-12,
                                                          "maxfev": 4000})
    u = lo + res.x * scale
    edge = [p for p, s in zip(names, res.x, strict=True) if min(s, 1 - s) < 1e-6]
    if edge:
        raise ValueError(f"the Laplace approximation is not defined: the posterior mode lies on "
                         f"the prior's bound in {', '.join(edge)}")
    mode = coords.natural(u[None, :])[0]
    crb = cramer_rao(operator, mode, noise)
    # d theta / d u at the mode: the Fisher information in u is D I D; its scale sets the
    # steps of the Hessian of the log-posterior (the observed curvature, which the
    # Laplace approximation is: with misfitting data or a skewed posterior it is not the
    # expected one)
    D = np.array([m if t == "log" else 1.0 for m, t in zip(mode, coords.transforms,
                                                            strict=True)])
    H_fisher = crb.information * np.outer(D, D) + np.diag(_prior_curvature(priors, coords, u))
    scale_u = np.sqrt(np.clip(np.diag(H_fisher), 0, None))
    if not np.all(scale_u > 0):
        raise ValueError("the Laplace approximation is not defined: the data carry no "
                         f"information on a parameter at the mode ({crb.message})")
    H = _hessian(coords, u, 0.05 / scale_u)
    if not np.all(np.isfinite(H)):
        raise ValueError("the Laplace approximation is not defined: the posterior mode lies "
                         "within a twentieth of a standard deviation of the prior's bound")
    d = np.sqrt(np.clip(np.diag(H), 0, None))
    ev = np.linalg.eigvalsh(0.5 * (H + H.T) / np.outer(d, d)) if np.all(d > 0) else [0.0]
    if not ev[0] > ev[-1] / SINGULAR_COND:
        raise ValueError("the Laplace approximation is not defined: the curvature of the "
                         "log-posterior at its mode, scaled to unit diagonal, is not positive "
                         f"definite (smallest eigenvalue {ev[0]:.3g}; {crb.message})")
    cov = np.linalg.inv(H / np.outer(d, d)) / np.outer(d, d)
    return Laplace(mode=mode, cov=0.5 * (cov + cov.T), parameters=tuple(names),
                   transforms=coords.transforms, noise=noise)


def _hessian(f, u: np.ndarray, h: np.ndarray) -> np.ndarray:
    """-d^2 f / du^2 at ``u`` by central differences with steps ``h``, in one batched call."""
    k = len(u)
    E = np.diag(h)
    rows = [u]
    for i in range(k):
        rows += [u + E[i], u - E[i]]
    for i in range(k):
        for j in range(i + 1, k):
            rows += [u + E[i] + E[j], u + E[i] - E[j], u - E[i] + E[j], u - E[i] - E[j]]
    v = f(np.array(rows))
    H = np.zeros((k, k))
    for i in range(k):
        H[i, i] = -(v[1 + 2 * i] - 2 * v[0] + v[2 + 2 * i]) / h[i] ** 2
    n = 1 + 2 * k
    for i in range(k):
        for j in range(i + 1, k):
            pp, pm, mp, mm = v[n:n + 4]
            n += 4
            H[i, j] = H[j, i] = -(pp - pm - mp + mm) / (4 * h[i] * h[j])
    return H


def _prior_curvature(priors, coords, u: np.ndarray) -> np.ndarray:
    """-d^2/du^2 of log pi(theta(u)) + log |d theta / du| per coordinate, at ``u``.

    Zero for a prior flat in its coordinate (uniform; log-uniform in log); central
    differences otherwise (the priors are smooth).
    """
    out = np.zeros(len(u))
    for i, (p, t) in enumerate(zip(priors.parameters, coords.transforms, strict=True)):
        prior = priors[p]
        if t == "identity":
            out[i] = prior.curvature(u[i])
            continue

        def g(x, prior=prior):
            return float(prior.logpdf(math.exp(x))) + x

        h = 1e-4 * max(1.0, abs(u[i]))
        out[i] = -(g(u[i] + h) - 2 * g(u[i]) + g(u[i] - h)) / h**2
    return out
