"""The sampled posterior: summaries by ArviZ, intervals, netCDF, plots."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..reports.figures import figure, save_png

__all__ = ["ESS_MIN", "RHAT_MAX", "Posterior", "axis_unit"]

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
        """ArviZ DataTree with the walkers as chains (``posterior`` and ``sample_stats``).

        Only the draws: :func:`bayesart.posterior.tree.inference_tree` adds the data, the
        pointwise log-likelihood, the predictive, the prior and the units (``bayesart
        run`` writes that one).
        """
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
             crlb: np.ndarray | None = None, center: np.ndarray | None = None,
             unit_name: str = "mm") -> list[Path]:
        """Trace, pair and marginal plots as PNG in ``out``, in the units of :func:`axis_unit`.

        ``marks`` maps a label (e.g. "LS", "MLE") to parameter values drawn on the
        marginals and the pair plot, with the posterior mean and the truth;
        ``crlb`` (k x k, about ``center``) adds the Cramér-Rao 95 % ellipse;
        ``unit_name`` is the scene's length unit (alpha's is its inverse square).
        """
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        return [_save(fig, out / f"{name}.png") for name, fig in
                self.figures(marks, crlb, center, unit_name).items()]

    def figures(self, marks: dict[str, dict[str, float]] | None = None,
                crlb: np.ndarray | None = None, center: np.ndarray | None = None,
                unit_name: str = "mm") -> dict:
        """The figures :meth:`plot` writes (``trace``, ``marginals``, ``pair``), unsaved."""
        import matplotlib

        k = len(self.names)
        scale = {n: axis_unit(n, unit_name)[0] for n in self.names}
        label = {n: axis_unit(n, unit_name)[1] for n in self.names}
        figs = {}
        fig, axes = figure(k, 1, figsize=(7, 1.8 * k), squeeze=False, sharex=True)
        for i, n in enumerate(self.names):
            ax = axes[i, 0]
            ax.plot(self.chain[:, :, i] * scale[n], lw=0.3, alpha=0.4)
            ax.set_ylabel(label[n])
        axes[-1, 0].set_xlabel("step after burn-in")
        fig.tight_layout()
        figs["trace"] = fig
        all_marks = dict(marks or {})
        all_marks["posterior mean"] = self.mean
        if self.truth:
            all_marks["truth"] = self.truth
        colors = dict(zip(all_marks, matplotlib.rcParams["axes.prop_cycle"].by_key()["color"],
                          strict=False))
        fig, axes = figure(1, k, figsize=(3.4 * k, 3), squeeze=False)
        for i, n in enumerate(self.names):
            ax = axes[0, i]
            ax.hist(self.draws[:, i] * scale[n], bins=60, density=True, color="0.75")
            for name, vals in all_marks.items():
                if n in vals:
                    ax.axvline(vals[n] * scale[n], color=colors[name], label=name, lw=1.3)
            ax.set_xlabel(label[n])
            ax.set_ylabel("posterior density")
        axes[0, 0].legend(fontsize=7)
        fig.tight_layout()
        figs["marginals"] = fig
        if len(self.parameters) >= 2:
            a, b = self.parameters[0], self.parameters[1]
            i, j = self._index(a), self._index(b)
            fig, ax = figure(figsize=(4.6, 4.2))
            d = self.draws
            ax.plot(d[:, i] * scale[a], d[:, j] * scale[b], ",", color="0.5", alpha=0.3)
            for name, vals in all_marks.items():
                if a in vals and b in vals:
                    ax.plot(vals[a] * scale[a], vals[b] * scale[b], "o", color=colors[name],
                            label=name)
            if crlb is not None and center is not None:
                ev, vec = np.linalg.eigh(np.asarray(crlb)[:2, :2])
                t = np.linspace(0, 2 * math.pi, 200)
                r = math.sqrt(5.991)  # 95 % of a chi-square with 2 degrees of freedom
                e = (vec @ (np.sqrt(np.maximum(ev, 0))[:, None] * np.array([np.cos(t),
                                                                            np.sin(t)]))) * r
                ax.plot((center[0] + e[0]) * scale[a], (center[1] + e[1]) * scale[b], "k--",
                        lw=1, label="Cramér-Rao 95 %")
            ax.set_xlabel(label[a])
            ax.set_ylabel(label[b])
            ax.legend(fontsize=7)
            fig.tight_layout()
            figs["pair"] = fig
        return figs


def axis_unit(name: str, unit_name: str = "mm") -> tuple[float, str]:
    """Scale and axis label of a sampled coordinate: G_s in MPa, alpha per length unit^2."""
    if name.startswith("G_"):
        return 1e-6, f"{name} [MPa]"
    if name == "alpha":
        return 1.0, f"α [{unit_name}⁻²]"
    if name == "log_var_displacement":
        return 1.0, "log σ²_u [log m²]"
    if name == "log_var_velocity":
        return 1.0, "log σ²_v [log m²/s²]"
    return 1.0, name


def _node(result):
    """The posterior group of an ArviZ result (a DataTree or its ``posterior`` child)."""
    children = getattr(result, "children", {})
    return result["posterior"] if "posterior" in children else result


def _save(fig, path: Path) -> Path:
    return save_png(fig, path)
