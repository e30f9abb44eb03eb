r"""The run's ArviZ DataTree: every group ArviZ's diagnostics, LOO and predictive checks read.

The root holds the whole chain after burn-in, so that ``arviz.summary`` of the file gives
the run's own r_hat and ESS (the run computes them from the same draws). A pointwise
log-likelihood of every draw would be large (15 000 scalars a draw on the default
scene), and ArviZ's LOO takes the draws of ``posterior`` and ``log_likelihood`` to be the
same ones (it divides the posterior's effective sample size by the log-likelihood's
draws). So the thinned draws, with their log-likelihood and predictive samples, are a
tree of their own, the child ``thinned``: ``arviz.loo(tree["thinned"], var_name=m)``,
``arviz.compare`` of two runs' ``thinned`` trees and ``arviz.loo_pit`` read it as they
read any model's. Groups of the root:

- ``posterior``: every draw after burn-in, in the parameters' units; ``sample_stats``:
  ``lp`` and ``acceptance`` (1 where the walker moved at that step, else 0);
- ``observed_data``: the measured scalars of each modality (dims ``displacement_obs``,
  ``velocity_obs``), with where and when each was measured as coordinates: ``x``, ``y``,
  ``z`` (scene units; a sample volume's centre), ``time`` (s), ``reference_time`` (s, or
  nan: the frame a displacement is measured from) and ``dir_x``, ``dir_y``, ``dir_z`` (the
  measured direction: a component's axis or a Doppler beam). They are read off the
  observation's rows, so synthetic and file data are described the same way;
- ``prior``: draws of the free parameters from their priors (an improper prior on the
  sampled log-variances has no draws);
- ``constant_data``: the points (scene units), the times, each row's sd and the
  reference variance of each modality, and with an approximation-error model its
  factor on the rows, ``{modality}_error_factor`` = S U diag(sqrt(lambda)) (rows, modes:
  the error's covariance on the rows is its product with its transpose);

and of ``thinned`` (``draws`` of them: every walker, evenly spaced steps, hundreds of
autocorrelation times apart and so nearly independent):

- ``posterior``: the thinned draws; ``observed_data``: the root's;
- ``log_likelihood``: log N(y_k | (S a(theta))_k, sigma_k^2) of every scalar (float64:
  across draws an entry's log-likelihood varies by as little as 1e-5 of itself, which
  float32 rounds flat and PSIS refuses), with sigma_k^2 = sigma_ref^2 / w_k: the
  dataset's variances (``noise = "known"``), the sampled ones (``"sample"``), or for
  ``"marginal"`` the conditional maximum-likelihood variance S_m(theta) / n_m at each draw
  (the variance itself was integrated out). Left out with an approximation-error model:
  its covariance correlates the scalars, so their log-likelihoods do not factor;
- ``posterior_predictive``: y_rep = S a(theta) + sigma_k z (float32), plus S e with e
  drawn from the approximation-error model when the dataset has one;

``units`` attributes on every variable, and the run's identity (scene, plan, package
version, reduced operator) on the root.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import xarray as xr

from ..likelihood.noise import LOG_VAR_NAMES
from ..measure.dataset import Dataset
from ..measure.observation import Observation
from ..operators.protocol import ForwardOperator
from .results import Posterior

__all__ = ["MODALITY_UNITS", "THINNED", "inference_tree", "row_coordinates", "thinned_steps",
           "thinned_tree"]

MODALITIES = ("displacement", "velocity")
MODALITY_UNITS = {"displacement": "m", "velocity": "m/s"}
THINNED = "thinned"  # the child tree of the thinned draws
LOG_VARIANCE_UNITS = dict(zip(LOG_VAR_NAMES, ("log(m^2)", "log(m^2/s^2)"), strict=True))


def row_coordinates(obs: Observation, modality: str, unit: float) -> dict[str, np.ndarray]:
    """Where, when and in which direction each row of ``modality`` measures.

    Parameters
    ----------
    obs : Observation
    modality : {"displacement", "velocity"}
    unit : float
        The scene's length unit in m (the points are returned in it).

    Returns
    -------
    dict
        ``x, y, z`` (the |S|-weighted mean of the row's points), ``time`` (of its positive
        entries), ``reference_time`` (of its negative entries, or nan) and ``dir_x, dir_y,
        dir_z`` (the unit direction of its positive entries), each of shape (K,).
    """
    rows = obs.rows(modality)
    S = rows.matrix.tocsr()
    K, p = S.shape[0], len(obs.times)
    points = np.asarray(getattr(obs, f"{modality}_points"))
    row = np.repeat(np.arange(K), np.diff(S.indptr))
    col, v = S.indices, S.data
    point, comp, t = col // (3 * p), (col // p) % 3, obs.times[col % p]
    a, pos, neg = np.abs(v), np.maximum(v, 0.0), np.maximum(-v, 0.0)

    def mean(weight, value):
        total = np.bincount(row, weight, minlength=K)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.bincount(row, weight * value, minlength=K) / total

    out = {c: mean(a, points[point, i]) / unit for i, c in enumerate("xyz")}
    out["time"] = mean(pos, t)
    out["reference_time"] = mean(neg, t)
    d = np.stack([np.bincount(row, pos * (comp == i), minlength=K) for i in range(3)], axis=1)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), np.finfo(float).tiny)
    out.update({f"dir_{c}": d[:, i] for i, c in enumerate("xyz")})
    return out


def thinned_tree(tree: xr.DataTree) -> xr.DataTree:
    """The tree of the thinned draws (``tree["thinned"]``; a tree without one, itself)."""
    return tree[THINNED] if THINNED in tree.children else tree


def thinned_steps(steps: int, walkers: int, draws: int) -> np.ndarray:
    """Evenly spaced steps so that every walker gives about ``draws / walkers`` draws."""
    per = max(1, min(steps, math.ceil(draws / walkers)))
    return np.unique(np.linspace(0, steps - 1, per).round().astype(int))


def _variances(post: Posterior, sel: np.ndarray, noise: str, data: Dataset,
               residual2: Mapping[str, np.ndarray], k: int) -> dict[str, np.ndarray]:
    """sigma_ref^2 of each modality at each thinned draw, shape (walkers, draws)."""
    out = {}
    for m in MODALITIES:
        if not data.n_entries[m]:
            continue
        if noise == "known":
            out[m] = np.full(residual2[m].shape[:2], float(data.noise[m]))
        elif noise == "sample":
            name = LOG_VAR_NAMES[MODALITIES.index(m)]
            out[m] = np.exp(post.chain[sel][:, :, post.names.index(name)].T)
        else:  # "marginal": the conditional maximum-likelihood variance
            w = data.observed.rows(m).weights
            out[m] = np.sum(w * residual2[m], axis=-1) / data.n_entries[m]
    return out


def inference_tree(post: Posterior, operator: ForwardOperator, data: Dataset, *,
                   noise: str = "known", unit: float = 1e-3, unit_name: str = "mm",
                   draws: int = 256, prior_draws: int = 1000, seed: int = 0,
                   attrs: Mapping[str, object] | None = None) -> xr.DataTree:
    """The complete DataTree of a posterior run (see the module notes).

    Parameters
    ----------
    post : Posterior
    operator : ForwardOperator
        The operator the posterior was sampled with.
    data : Dataset
    noise : {"known", "marginal", "sample"}
        The noise treatment the posterior was sampled with.
    unit, unit_name : float, str
        The scene's length unit (m) and its name: the points' unit and alpha's.
    draws : int
        About how many draws (over all walkers) the ``thinned`` tree holds; 0 leaves it
        out (no pointwise log-likelihood, no predictive samples).
    prior_draws : int
        Draws of the prior (0: no ``prior`` group).
    seed : int
        Seeds the predictive noise and the prior draws.
    attrs : mapping, optional
        Attributes of the root (the run's identity).
    """
    rng = np.random.default_rng(seed)
    obs = data.observed
    k = len(post.parameters)
    steps, walkers, _ = post.chain.shape
    sel = thinned_steps(steps, walkers, draws) if draws else np.arange(0)
    thetas = post.chain[sel][:, :, :k]  # (draws, walkers, k)
    pred = {m: np.empty((walkers, len(sel), obs.n_entries[m])) for m in MODALITIES}
    err = data.model_error
    error_mean = {m: np.zeros_like(v) for m, v in pred.items()}  # S e_bar(theta) of each draw
    for d in range(len(sel)):
        for w in range(walkers):
            prediction = operator.predict(thetas[d, w])
            a = obs.predicted(prediction)
            mean = None if err is None else err.mean_at(prediction)
            for m, v in zip(MODALITIES, a, strict=True):
                pred[m][w, d] = v
                if mean is not None and len(v):
                    error_mean[m][w, d] = obs.rows(m).matrix @ mean[m]
    r2 = {m: (obs.rows(m).value - pred[m]) ** 2 for m in MODALITIES}
    s2 = _variances(post, sel, noise, data, r2, k)
    units = {p: ("Pa" if p == "G_s" else f"1/{unit_name}^2") for p in post.parameters}
    units.update(LOG_VARIANCE_UNITS)

    def dataset(values: dict[str, np.ndarray], dims: dict[str, tuple[str, ...]],
                var_units: dict[str, str], coords: dict | None = None) -> xr.Dataset:
        return xr.Dataset({n: xr.DataArray(v, dims=dims[n], attrs={"units": var_units[n]})
                           for n, v in values.items()}, coords=coords)

    chain_draw = ("chain", "draw")
    full = {"chain": np.arange(walkers), "draw": np.arange(steps)}
    posterior = dataset({n: post.chain[:, :, i].T for i, n in enumerate(post.names)},
                        dict.fromkeys(post.names, chain_draw), units, full)
    moved = np.ones((steps, walkers))
    moved[1:] = np.any(post.chain[1:] != post.chain[:-1], axis=-1)
    stats = xr.Dataset({"lp": xr.DataArray(post.log_prob.T, dims=chain_draw,
                                           attrs={"units": "log density"}),
                        "acceptance": xr.DataArray(moved.T, dims=chain_draw, attrs={
                            "units": "", "meaning": "1 where the walker moved at this step "
                                                    "(the first step counts as moved)"})},
                       coords=full)
    active = [m for m in MODALITIES if obs.n_entries[m]]
    obs_dims = {m: (f"{m}_obs",) for m in active}
    obs_coords = {}
    for m in active:
        for c, v in row_coordinates(obs, m, unit).items():
            obs_coords[f"{m}_{c}"] = ((f"{m}_obs",), v, {
                "units": unit_name if c in "xyz" else "s" if "time" in c else ""})
    observed = dataset({m: obs.rows(m).value for m in active}, obs_dims, MODALITY_UNITS,
                       obs_coords)
    thin = {"chain": np.arange(walkers), "draw": sel}
    # the error model's factor on the rows, F = S U diag(sqrt(lambda)): C_e = F F^T there
    factor = {} if err is None else {
        m: np.asarray(obs.rows(m).matrix @ (err.basis[m] * np.sqrt(err.variances[m])))
        for m in active}
    loglik, predictive = {}, {}
    for m in active:
        w = obs.rows(m).weights
        var = s2[m][:, :, None] / w  # sigma_k^2, (walkers, draws, K)
        # float64: an entry's log-likelihood varies across draws by as little as 1e-5 of
        # itself, which float32's 6e-8 rounds to a few levels (PSIS then refuses the tail)
        loglik[m] = -0.5 * (r2[m] / var + np.log(2 * math.pi * var))
        rep = pred[m] + np.sqrt(var) * rng.standard_normal(var.shape)
        if err is not None:  # y_rep = S (a + e) + noise, e ~ N(e_bar(theta), C_e)
            F = factor[m]
            rep += error_mean[m] + rng.standard_normal((*var.shape[:2], F.shape[1])) @ F.T
        predictive[m] = rep.astype(np.float32)
    pred_dims = {m: (*chain_draw, f"{m}_obs") for m in active}
    log_likelihood = dataset(loglik, pred_dims, dict.fromkeys(active, "log density"), thin)
    posterior_predictive = dataset(predictive, pred_dims, MODALITY_UNITS, thin)
    groups = {"posterior": posterior, "sample_stats": stats, "observed_data": observed}
    if len(sel):
        thinned = dataset({n: post.chain[sel, :, i].T for i, n in enumerate(post.names)},
                          dict.fromkeys(post.names, chain_draw), units, thin)
        groups[f"{THINNED}/posterior"] = thinned
        groups[f"{THINNED}/observed_data"] = observed
        groups[f"{THINNED}/posterior_predictive"] = posterior_predictive
        if err is None:  # with one, the entries' log-likelihoods do not factor
            groups[f"{THINNED}/log_likelihood"] = log_likelihood
    if post.priors is not None and prior_draws:
        x = post.priors.ordered(post.parameters).sample(rng, prior_draws)
        groups["prior"] = dataset({p: x[None, :, i] for i, p in enumerate(post.parameters)},
                                  dict.fromkeys(post.parameters, chain_draw), units,
                                  {"chain": [0], "draw": np.arange(prior_draws)})
    const = {"times": (("time",), np.asarray(obs.times), "s")}
    for m in MODALITIES:
        const[f"{m}_points"] = ((f"{m}_point", "xyz"),
                                np.asarray(getattr(obs, f"{m}_points")) / unit, unit_name)
    for m in active:
        ref = float(data.noise[m])
        if math.isfinite(ref):  # the dataset's sds (unknown noise: none)
            const[f"{m}_sigma"] = ((f"{m}_obs",), np.sqrt(ref / obs.rows(m).weights),
                                   MODALITY_UNITS[m])
            const[f"{m}_reference_variance"] = ((), ref, f"({MODALITY_UNITS[m]})^2")
        if m in factor:
            const[f"{m}_error_factor"] = ((f"{m}_obs", f"{m}_error_mode"), factor[m],
                                          MODALITY_UNITS[m])
    groups["constant_data"] = xr.Dataset(
        {n: xr.DataArray(v, dims=d, attrs={"units": u}) for n, (d, v, u) in const.items()},
        coords={"xyz": ["x", "y", "z"]})
    tree = xr.DataTree.from_dict(groups)
    tree.attrs.update({"draws": int(walkers * steps), "thinned_draws": int(walkers * len(sel)),
                       "draws_note": f"posterior: every step after burn-in ({steps}) of each of "
                                     f"the {walkers} walkers; thinned: {len(sel)} evenly spaced "
                                     "steps of each, with their pointwise log-likelihood and "
                                     "predictive samples (arviz.loo(tree['thinned']))",
                       "noise": noise,
                       **(attrs or {})})
    return tree
