r"""Posterior sampling with emcee: vectorized likelihood, checkpoints, autocorrelation stopping.

The log-posterior of all walkers is one call of the batched
:class:`~bayesart.posterior.density.LogPosterior` (emcee ``vectorize=True``), with
one of three treatments of the noise (:mod:`bayesart.likelihood.noise`): ``"known"``,
``"marginal"`` (integrated out under the Jeffreys prior) or ``"sample"`` (the
log-variances sampled with the parameters), and the exact or the interpolated misfit.
The walkers propose by differential evolution (:func:`ensemble_moves`; emcee's stretch
move on request), which follows the curved (G_s, alpha) ridge.

A run goes in chunks of ``check_every`` steps. After each chunk the chain is
written to the checkpoint (HDF5, through a temporary file and a rename, so a
kill leaves the previous checkpoint whole) together with the random state,
and the integrated autocorrelation time tau is estimated; the run stops when
the chain is at least ``tau_multiple`` tau long, tau has settled to 1 % and the
draws after burn-in pass r_hat <= 1.01 and ess_bulk >= 400 (the walkers taken
as chains), or when ``max_steps`` is reached. Burn-in of ``ceil(burn_in_tau * tau)`` steps is
discarded.

The walkers move in each prior's own coordinate (log alpha for a log-uniform
prior, where the prior is flat; :class:`SamplingCoordinates`), with the Jacobian
in the density; tau and the stopping rule are of that chain. They start in a
ball of about one Cramér-Rao standard deviation around the estimate, so that
r_hat across walkers is evidence against a walker stuck away from the mass.

A killed run started again with the same arguments resumes from its checkpoint
and gives the chain an uninterrupted run would have given.
"""

from __future__ import annotations

import hashlib
import math
import time
import warnings
from collections.abc import Mapping
from pathlib import Path

import emcee
import numpy as np
from tqdm.auto import tqdm

from ..cache import atomic_path
from ..estimation import cramer_rao, estimate
from ..likelihood.noise import known_variances
from ..measure.dataset import Dataset
from ..operators.protocol import ForwardOperator, HasJacobian, Projecting
from .density import COORDINATES, LogPosterior, SamplingCoordinates, check_likelihood
from .priors import Priors
from .results import ESS_MIN, RHAT_MAX, Posterior

__all__ = ["MOVES", "ensemble_moves", "sample_posterior"]

MOVES = ("de", "stretch")


def ensemble_moves(name: str) -> emcee.moves.Move | None:
    """The emcee proposal for ``name``: ``"de"`` or ``"stretch"`` (emcee's default, None).

    ``"de"`` is differential evolution (ter Braak 2006): a walker jumps along the
    difference of two others, which follows a curved ridge such as (G_s, alpha) far better
    than the stretch move. On the coarse quickstart posterior (a ridge over the whole prior
    box) tau fell from 150-170 steps to 29-34. emcee's snooker variant is not offered: in
    emcee 3.1.6 it normalises the direction by the square root of its length, and on a
    Gaussian its posterior sd came out 24 of its own standard errors too small.
    """
    if name == "stretch":
        return None
    if name == "de":
        return emcee.moves.DEMove()
    raise ValueError(f"`moves` must be one of {MOVES}, but got {name!r}")


def _diagnostics_pass(chain: np.ndarray) -> bool:
    """r_hat <= 1.01 and ess_bulk >= 400 for every coordinate (walkers as chains)."""
    from arviz_stats.base import array_stats

    x = np.transpose(chain, (1, 0, 2))  # (walkers, steps, ndim)
    rhat = array_stats.rhat(x, chain_axis=0, draw_axis=1)
    ess = array_stats.ess(x, chain_axis=0, draw_axis=1, method="bulk")
    return bool(np.all(rhat <= RHAT_MAX) and np.all(ess >= ESS_MIN))


def _digest(*parts) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(np.ascontiguousarray(p).tobytes() if isinstance(p, np.ndarray)
                 else repr(p).encode())
    return h.hexdigest()[:16]


def _save_checkpoint(path: Path, backend: emcee.backends.Backend, state: emcee.State,
                     meta: dict) -> None:
    import h5py

    with atomic_path(path) as tmp:
        it = backend.iteration
        with h5py.File(tmp, "w") as f:
            f.create_dataset("chain", data=backend.chain[:it])
            f.create_dataset("log_prob", data=backend.log_prob[:it])
            f.create_dataset("accepted", data=backend.accepted)
            name, keys, pos, has_gauss, cached = state.random_state
            f.create_dataset("random_keys", data=keys)
            f.attrs.update({"random_name": name, "random_pos": pos,
                            "random_has_gauss": has_gauss, "random_cached": cached,
                            "iteration": it, "complete": True, **meta})


def _load_checkpoint(path: Path, meta: dict):
    """(backend, state) from a checkpoint that matches ``meta``, or None (with a warning)."""
    import h5py

    if not path.is_file():
        return None
    try:
        with h5py.File(path, "r") as f:
            a = dict(f.attrs)
            if not a.get("complete"):
                raise ValueError("incomplete checkpoint")
            for k, v in meta.items():
                if str(a.get(k)) != str(v):
                    warnings.warn(f"checkpoint {path} is of another run ({k} differs); "
                                  "starting afresh", stacklevel=3)
                    return None
            chain, log_prob = f["chain"][()], f["log_prob"][()]
            accepted = f["accepted"][()]
            rstate = (str(a["random_name"]), f["random_keys"][()], int(a["random_pos"]),
                      int(a["random_has_gauss"]), float(a["random_cached"]))
    except (OSError, KeyError, ValueError) as exc:
        warnings.warn(f"checkpoint {path} is unreadable ({exc}); starting afresh", stacklevel=3)
        return None
    it, nw, nd = chain.shape
    backend = emcee.backends.Backend()
    backend.reset(nw, nd)
    backend.grow(it, None)
    backend.chain[:] = chain
    backend.log_prob[:] = log_prob
    backend.accepted[:] = accepted
    backend.iteration = it
    backend.random_state = rstate
    state = emcee.State(chain[-1], log_prob=log_prob[-1], random_state=rstate)
    return backend, state


def _start(coords: SamplingCoordinates, start, n_walkers: int, rng: np.random.Generator,
           ball: float) -> tuple[np.ndarray, dict]:
    """Walkers (sampling coordinates) in a ball around ``start`` (by default the MLE).

    The ball is ``ball`` estimated standard deviations wide in each sampling
    coordinate (at most the prior's width there), so with ``ball = 1`` the walkers
    start over the posterior's own size and r_hat across walkers can detect a walker
    stuck away from the mass. Draws outside the prior are drawn again.
    """
    log_post = coords.log_post
    op, priors, data = log_post.op, log_post.priors, log_post.data
    box = priors.box()
    if isinstance(start, str):
        if start != "prior":
            raise ValueError(f"`start` must be 'prior', values of {op.parameters} or None, but "
                             f"got {start!r}")
        if log_post.noise == "sample":
            raise ValueError("`start` = 'prior' needs the noise variances known or marginalized; "
                             "with noise = 'sample' start from an estimate (start=None)")
        return coords.sampling(priors.sample(rng, n_walkers)), {"start": "prior"}
    if start is None:
        method = "mle" if isinstance(op, HasJacobian) else "ls-nelder-mead"
        if log_post.noise == "known" and isinstance(op, HasJacobian):
            method = "ls-trust-region"
        est = estimate(op, data, method=method, box=box)
        x0 = est.x
        # the estimate's noise variances (None for a modality without data); "noise" is
        # the run's treatment of the noise
        info = {"start": "estimate", "method": method, "x": est.x.tolist(),
                "success": est.success,
                "start_noise": known_variances(est.noise)}
        noise = est.noise
        sd = np.sqrt(np.diag(est.cov)) if est.cov is not None else None
    else:
        x0 = np.asarray([start[p] for p in op.parameters] if isinstance(start, Mapping)
                        else start, dtype=float).ravel()
        if x0.shape != (log_post.k,):
            raise ValueError(f"`start` must hold {log_post.k} values {op.parameters}, "
                             f"but got {x0}")
        info = {"start": "given", "x": x0.tolist()}
        noise, sd = data.noise, _crlb_sd(op, x0, data.noise)
    priors.check_start(x0)
    k = log_post.k
    lo = coords.sampling(np.array([[box[p][0] for p in op.parameters]]))[0, :k]
    hi = coords.sampling(np.array([[box[p][1] for p in op.parameters]]))[0, :k]
    width = hi - lo
    u0 = coords.sampling(x0[None, :])[0, :k]
    if sd is not None and np.all(np.isfinite(sd)):
        # d u / d theta at x0: 1, or 1 / theta for a log coordinate
        scale = np.array([1 / x if t == "log" else 1.0 for x, t in zip(x0, coords.transforms,
                                                                         strict=True)])
        spread = ball * np.minimum(sd * scale, width)
    else:
        spread = ball * width
    U = u0 + spread * rng.standard_normal((n_walkers, k))
    for _ in range(100):  # redraw the walkers outside the prior's box
        out = np.any((U <= lo) | (U >= hi), axis=1)
        if not np.any(out):
            break
        U[out] = u0 + spread * rng.standard_normal((int(out.sum()), k))
    U = np.clip(U, lo + 1e-9 * width, hi - 1e-9 * width)
    if log_post.noise == "sample":
        lv = []
        for m in log_post.active:
            s2 = noise.get(m, math.nan)
            if not (s2 > 0):
                s2 = data.noise.get(m, math.nan)
            if not (s2 > 0):
                y = data.observed.rows(m).value
                s2 = float(np.var(y)) * 1e-2
            lv.append(math.log(s2))
        U = np.column_stack([U, np.array(lv) + 1e-3 * rng.standard_normal((n_walkers, len(lv)))])
    return U, info


def _crlb_sd(operator: ForwardOperator, x0: np.ndarray, noise: Mapping[str, float]) -> np.ndarray | None:
    """Cramér-Rao sd at ``x0`` with known noise, or None (unknown noise, not identifiable)."""
    if not all(v > 0 for v in noise.values()):
        return None
    try:
        crb = cramer_rao(operator, x0, noise)
    except ValueError:
        return None
    return crb.sd if crb.identifiable else None


def sample_posterior(operator: ForwardOperator, data: Dataset, priors: Priors | Mapping,
                     noise: str = "known",
                     n_walkers: int = 32, max_steps: int = 20000, check_every: int = 500,
                     tau_multiple: float = 50.0, burn_in_tau: float = 2.0,
                     checkpoint: str | Path | None = None, seed: int = 0, start=None,
                     ball: float = 1.0, progress: bool = False,
                     likelihood: str = "exact", coordinates: str = "prior",
                     moves: str = "de", measure_cost: bool = False) -> Posterior:
    """Sample the posterior of the free parameters of ``operator`` given ``data``.

    Parameters
    ----------
    operator : ForwardOperator
        The reduced operator (batched likelihood) or any operator with ``predict``.
    data : Dataset
    priors : Priors or mapping
        A prior for each free parameter (:class:`~bayesart.posterior.priors.Priors`
        or plan tables).
    noise : {"known", "marginal", "sample"}
        Treatment of the noise variances (see the module notes).
    n_walkers : int
        emcee walkers (at least twice the number of sampled coordinates).
    max_steps : int
        Step budget.
    check_every : int
        Steps between checkpoints and autocorrelation checks.
    tau_multiple : float
        Stop when the chain is this many autocorrelation times long.
    burn_in_tau : float
        Burn-in discarded, in autocorrelation times (at least 2).
    checkpoint : path, optional
        HDF5 checkpoint; an existing one of the same run is resumed.
    seed : int
        Seeds the walkers' start and emcee's random state.
    start : array_like, mapping or "prior", optional
        Centre of the walkers' start; by default a least-squares or
        maximum-likelihood estimate. ``"prior"`` draws each walker from the
        prior instead (over-dispersed: for posteriors with several modes or a
        ridge, e.g. alpha where G_s is near G_0).
    ball : float
        Start spread, in estimated standard deviations of each sampling coordinate
        (at most the prior's width); 1 starts the walkers over-dispersed, over the
        posterior's own size.
    progress : bool
        Show a progress bar over the step budget (updated after each chunk).
    measure_cost : bool
        After the chain, time the log-posterior of a reduced operator in batches of 1024
        prior draws (``run["likelihood"]["batched_s_per_theta"]``); off by default, so
        that the trials of a study do not pay for it.
    likelihood : {"exact", "interpolated"}
        The reduced operator's exact misfit, or its checked Chebyshev interpolant over
        the operator's box (about 1 us per theta instead of ~70; see the module notes).
        The run's ``likelihood`` entry says which was used and the interpolant's error.
    coordinates : {"prior", "natural"}
        Where the walkers move: in each prior's own coordinate (log alpha for a
        log-uniform prior; see :class:`SamplingCoordinates`), or in the parameters
        as they are. The returned chain is in the parameters' units either way, and
        its ``log_prob`` is the log-density of the parameters.
    moves : {"de", "stretch"}
        The walkers' proposal: differential evolution, or emcee's stretch move (see
        :func:`ensemble_moves`).

    Returns
    -------
    Posterior
    """
    if not isinstance(priors, Priors):
        priors = Priors(priors)
    check_likelihood(likelihood, operator)
    if coordinates not in COORDINATES:
        raise ValueError(f"`coordinates` must be one of {COORDINATES}, but got {coordinates!r}")
    log_post = LogPosterior(operator, data, priors, noise)
    coords = SamplingCoordinates(log_post, natural=coordinates == "natural")
    ndim = log_post.ndim
    proposal = ensemble_moves(moves)
    for name, v, low in (("n_walkers", n_walkers, 2 * ndim), ("max_steps", max_steps, 1),
                         ("check_every", check_every, 1)):
        if not isinstance(v, int | np.integer) or v < low:
            raise ValueError(f"`{name}` must be an integer >= {low}, but got {v!r}")
    if not (tau_multiple > 0 and burn_in_tau >= 2):
        raise ValueError(f"`tau_multiple` must be > 0 and `burn_in_tau` >= 2, but got "
                         f"{tau_multiple} and {burn_in_tau}")
    wall = time.perf_counter()
    if likelihood == "interpolated":
        log_post.interpolate()
    obs = data.observed
    parts = (obs.displacement.value, obs.velocity.value, log_post.names, noise,
             n_walkers, seed, repr(sorted(priors.as_dict().items())), start, ball, check_every,
             coords.transforms, *((moves,) if moves != "stretch" else ()))
    meta = {"run": _digest(*parts, *(("interpolated",) if log_post.interpolant else ()))}
    path = Path(checkpoint) if checkpoint is not None else None
    resumed = _load_checkpoint(path, meta) if path is not None else None
    if resumed is not None:
        backend, state = resumed
        start_info = {"start": "checkpoint", "iteration": backend.iteration}
    else:
        rng = np.random.default_rng(seed)
        X0, start_info = _start(coords, start, n_walkers, rng, ball)
        backend = emcee.backends.Backend()
        rs = np.random.RandomState(np.random.SeedSequence(seed).generate_state(1)[0])
        state = emcee.State(X0, random_state=rs.get_state())
    sampler = emcee.EnsembleSampler(n_walkers, ndim, coords, vectorize=True, backend=backend,
                                    moves=proposal)
    if resumed is None:
        sampler.random_state = state.random_state

    def tau_at(it: int) -> np.ndarray:
        chain = backend.get_chain()[:it]
        return emcee.autocorr.integrated_time(chain, tol=0, quiet=True)

    def unmet(tau, old_tau, it) -> str:
        """The first stopping criterion the chain fails at step ``it``, or "" if none."""
        if not np.all(np.isfinite(tau)) or it < tau_multiple * np.max(tau):
            return f"the chain is not {tau_multiple:g} autocorrelation times long"
        if old_tau is None or not np.all(np.abs(old_tau - tau) < 0.01 * tau):
            return "tau has not settled to 1 % between checks"
        burn = int(math.ceil(burn_in_tau * np.max(tau)))
        if not _diagnostics_pass(backend.get_chain()[burn:it]):
            return f"r_hat > {RHAT_MAX} or ess_bulk < {ESS_MIN} across the walkers"
        return ""

    reason, tau, old_tau, failed = "max_steps", None, None, "no check was made"
    if resumed is not None:  # redo the checks an uninterrupted run made at this point
        it = backend.iteration
        tau = tau_at(it)
        old_tau = tau_at(it - check_every) if it >= 2 * check_every else None
        failed = unmet(tau, old_tau, it)
        if not failed:
            reason = "converged"
        old_tau = tau
    bar = tqdm(total=max_steps, initial=backend.iteration, desc="sampling", unit="step",
               disable=not progress)
    while reason != "converged" and backend.iteration < max_steps:
        n = min(check_every, max_steps - backend.iteration)
        state = sampler.run_mcmc(state, n, skip_initial_state_check=True)
        bar.update(n)
        if path is not None:
            _save_checkpoint(path, backend, state, meta)
        tau = tau_at(backend.iteration)
        failed = unmet(tau, old_tau, backend.iteration)
        if not failed:
            reason = "converged"
            break
        old_tau = tau
    bar.close()
    steps = backend.iteration
    if tau is None or not np.all(np.isfinite(tau)):
        tau = np.full(ndim, np.nan)
    tau_max = float(np.nanmax(tau)) if np.any(np.isfinite(tau)) else float(steps)
    burn = min(int(math.ceil(burn_in_tau * tau_max)), steps - 1)
    sampled = backend.get_chain(discard=burn)  # (steps, walkers, ndim), sampling coordinates
    chain = coords.natural(sampled)
    log_prob = backend.get_log_prob(discard=burn) - coords.log_jacobian(sampled)
    taus = ", ".join(f"{n} {t:.1f}" for n, t in zip(log_post.names, tau, strict=True))
    why = (f"chain >= {tau_multiple:g} tau, tau settled, r_hat <= {RHAT_MAX}, ess_bulk >= "
           f"{ESS_MIN}" if reason == "converged"
           else f"step budget {max_steps} reached")
    message = (f"{steps} steps x {n_walkers} walkers ({why}); tau = {taus}; discarded {burn} "
               f"steps (>= {burn_in_tau:g} tau) as burn-in")
    if reason != "converged":
        warnings.warn(f"the chain did not converge in {max_steps} steps: {failed} ({message})",
                      stacklevel=2)
    run = {"steps": steps, "n_walkers": n_walkers, "burn_in": burn, "tau": tau.tolist(),
           "stopping": reason, "message": message,
           "acceptance": float(np.mean(backend.accepted) / max(steps, 1)),
           "wall_time_s": time.perf_counter() - wall, "likelihood_calls": log_post.calls,
           "noise": noise, "moves": moves, "likelihood": log_post.likelihood_info,
           "coordinates": dict(zip(log_post.priors.parameters, coords.transforms, strict=True)),
           **start_info}
    if measure_cost and isinstance(operator, Projecting):  # what one theta costs in a batch
        run["likelihood"]["batched_s_per_theta"] = log_post.batched_cost(repeats=3)
    return Posterior(chain=chain, log_prob=log_prob, names=log_post.names,
                     parameters=tuple(operator.parameters), run=run,
                     truth=data.truth, priors=log_post.priors)
