r"""Fisher information, Cramér-Rao and Van Trees bounds, identifiability.

For independent Gaussian noise of per-entry variances sigma_u^2, sigma_v^2,

    I(theta) = J_u^T J_u / sigma_u^2 + J_v^T J_v / sigma_v^2,

with J the derivatives of all predicted entries (all points, directions and
times) in the free parameters; CRLB = I^-1 bounds the covariance of any
unbiased estimator. The Bayesian (Van Trees) bound with a prior pi is
(E_pi[I(theta)] + I_prior)^-1, I_prior = E_pi[(d log pi)(d log pi)^T] (the
prior's own Fisher information, not its curvature at a point); it bounds the
mean squared error of any estimator averaged over the prior, provided the prior
density vanishes on the boundary of its support. A uniform or log-uniform prior
on a box does not, and for it no Van Trees bound is given.

At G_s = G_0 the stiffening field has no amplitude: alpha has no effect on any
prediction and the Fisher matrix is singular. The result then says so
(``identifiable`` False, a ``message``) and holds no bounds.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..likelihood.gaussian import check_matches
from ..likelihood.model_error import RowError
from ..measure.dataset import MODALITIES
from ..measure.observation import Observation
from ..operators.protocol import ForwardOperator, HasJacobian

__all__ = ["CramerRao", "cramer_rao", "fisher_information", "parameter_scales", "van_trees"]

SINGULAR_COND = 1e12  # of the Fisher matrix scaled to unit diagonal


@dataclass(frozen=True)
class CramerRao:
    """Fisher information and the Cramér-Rao bound at one parameter value.

    Attributes
    ----------
    theta : ndarray
        Where the bound holds.
    parameters : tuple of str
    information : ndarray, shape (k, k)
        Fisher information of the combined data.
    information_by_modality : dict
        The displacement and the velocity parts (they add to ``information``).
    share : dict
        Per modality, the share of each parameter's information it carries,
        I_m[i, i] / I[i, i].
    identifiable : bool
        False when the Fisher matrix is singular to working precision.
    condition : float
        Condition number of the Fisher matrix scaled to unit diagonal (inf when
        a parameter carries no information).
    weakest_direction : ndarray
        Unit vector (in parameters relative to their scales, :func:`parameter_scales`) of
        the smallest eigenvalue of the relative Fisher matrix diag(s) I diag(s).
    message : str
    crlb : ndarray or None
        I^-1 (variances and covariances), None when not identifiable.
    relative_crlb : ndarray or None
        CRLB_ii / s_i^2 per parameter: relative to theta_i for the moduli and alpha, in
        length_unit^2 (z0, r0) and rad^2 (phi0) for the centre.
    """

    theta: np.ndarray
    parameters: tuple[str, ...]
    information: np.ndarray
    information_by_modality: dict[str, np.ndarray]
    share: dict[str, np.ndarray]
    identifiable: bool
    condition: float
    weakest_direction: np.ndarray
    message: str
    crlb: np.ndarray | None
    relative_crlb: np.ndarray | None

    @property
    def sd(self) -> np.ndarray | None:
        """Cramér-Rao standard deviations sqrt(CRLB_ii)."""
        return None if self.crlb is None else np.sqrt(np.diag(self.crlb))


def _jacobians(operator: ForwardOperator, theta: np.ndarray, step: float | None,
               observation: Observation | None = None, error: RowError | None = None):
    Ju, Jv = _entry_jacobians(operator, theta, step)
    if observation is None:
        if error is not None:
            raise ValueError("an approximation-error model acts on a dataset's rows: pass its "
                             "`observation` too")
        return Ju, Jv
    check_matches(operator, observation)
    Su, Sv = observation.displacement.whitened()[0] @ Ju, observation.velocity.whitened()[0] @ Jv
    if error is not None:  # the error-inclusive model's information: W S (I + C F) J
        Su = error.whiten("displacement", error.correct("displacement", Su, Ju, Jv))
        Sv = error.whiten("velocity", error.correct("velocity", Sv, Ju, Jv))
    return Su, Sv


def _entry_jacobians(operator: ForwardOperator, theta: np.ndarray, step: float | None):
    if step is None and isinstance(operator, HasJacobian):
        Ju, Jv = operator.jacobian(theta)
        k = Ju.shape[-1]
        return Ju.reshape(-1, k), Jv.reshape(-1, k)
    h = 1e-4 if step is None else step
    # a step relative to each parameter's scale: its value for the moduli and alpha, one
    # length unit or radian for the centre (a step relative to z0 = 0 or phi0 = 0 is zero)
    scales = parameter_scales(theta, operator.parameters)
    cols_u, cols_v = [], []
    for i in range(len(theta)):
        d = h * scales[i]
        tp, tm = theta.copy(), theta.copy()
        tp[i] += d
        tm[i] -= d
        p, m = operator.predict(tp), operator.predict(tm)
        cols_u.append((p.displacement - m.displacement).ravel() / (2 * d))
        cols_v.append((p.velocity - m.velocity).ravel() / (2 * d))
    return np.column_stack(cols_u), np.column_stack(cols_v)


def fisher_information(operator: ForwardOperator, theta, noise: Mapping[str, float],
                       step: float | None = None, observation: Observation | None = None,
                       error: RowError | None = None) -> dict[str, np.ndarray]:
    """Fisher information of each modality at ``theta`` (``"displacement"``, ``"velocity"``).

    Uses ``operator.jacobian`` when it has one and ``step`` is None, else
    central differences of ``predict`` with step ``step`` (1e-4) times each parameter's
    scale (:func:`parameter_scales`: its value for the moduli and alpha, one length unit
    for z0 and r0, one radian for phi0).
    A modality without entries, or with infinite variance, carries none. With an
    ``observation`` the information is that of its rows, each with its weight
    (``noise`` then holds the reference variances, as a dataset's ``noise`` does);
    with an ``error`` model on its rows, that of the error-inclusive model.
    """
    theta = np.atleast_1d(np.asarray(theta, dtype=float))
    Ju, Jv = _jacobians(operator, theta, step, observation, error)
    out = {}
    for k, J in zip(MODALITIES, (Ju, Jv), strict=True):
        s2 = float(noise[k])
        if J.size and not (s2 > 0):
            raise ValueError(f"`noise[{k!r}]` must be a positive variance for the Fisher "
                             f"information (noise-free data give none), but got {s2}")
        out[k] = (J.T @ J / s2) if J.size and math.isfinite(s2) else np.zeros((len(theta),) * 2)
    return out


def parameter_scales(theta: np.ndarray, parameters) -> np.ndarray:
    """The scale each parameter's error is measured in.

    Its value for the moduli and alpha (relative errors, d theta / theta); 1 for the
    centre's z0 and r0 (length_unit) and phi0 (rad), whose values have no natural origin.
    """
    return np.array([1.0 if p in ("z0", "phi0", "r0") or t == 0 else float(t)
                     for t, p in zip(theta, parameters, strict=True)])


def _bounds(theta, parameters, parts: dict[str, np.ndarray]) -> CramerRao:
    info = sum(parts.values())
    d = np.sqrt(np.clip(np.diag(info), 0, None))
    scale = parameter_scales(theta, parameters)
    rel = info * np.outer(scale, scale)
    ev, vecs = np.linalg.eigh(0.5 * (rel + rel.T))
    weakest = vecs[:, 0] * np.sign(vecs[np.argmax(np.abs(vecs[:, 0])), 0])
    diag = np.diag(info)
    share = {k: np.divide(np.diag(v), diag, out=np.zeros_like(diag), where=diag > 0)
             for k, v in parts.items()}
    if np.any(d == 0):
        cond = math.inf
    else:
        s = np.linalg.eigvalsh(info / np.outer(d, d))
        cond = math.inf if s[0] <= 0 else float(s[-1] / s[0])
    identifiable = cond < SINGULAR_COND
    if identifiable:
        crlb = np.linalg.inv(info / np.outer(d, d)) / np.outer(d, d)
        crlb = 0.5 * (crlb + crlb.T)
        relative = np.diag(crlb) / scale**2
        message = f"identifiable (condition number {cond:.3g})"
    else:
        crlb = relative = None
        dead = [p for p, di in zip(parameters, d, strict=True) if di == 0]
        names = ", ".join(f"{p} {c:+.3f}" for p, c in zip(parameters, weakest, strict=True))
        if dead:
            message = (f"not identifiable: the data carry no information on {', '.join(dead)}"
                       " (its derivative is zero")
            if "alpha" in dead and "G_s" in parameters:
                message += "; at G_s = G_0 the stiffening has no amplitude, so alpha has no "
                message += "effect"
            message += "); fix it or give it an informative prior"
        else:
            message = (f"not identifiable: the Fisher matrix is singular to working precision "
                       f"(condition number {cond:.3g}); weakest direction ({names})")
    return CramerRao(theta=theta, parameters=tuple(parameters), information=info,
                     information_by_modality=parts, share=share, identifiable=identifiable,
                     condition=cond, weakest_direction=weakest, message=message, crlb=crlb,
                     relative_crlb=relative)


def cramer_rao(operator: ForwardOperator, theta, noise: Mapping[str, float],
               step: float | None = None, observation: Observation | None = None,
               error: RowError | None = None) -> CramerRao:
    """Cramér-Rao bound of the free parameters of ``operator`` at ``theta``.

    Parameters
    ----------
    operator : ForwardOperator
    theta : array_like or mapping
        Free parameter values, in the order of ``operator.parameters``.
    noise : mapping
        Per-entry noise variances ``{"displacement": m^2, "velocity": m^2/s^2}``.
    step : float, optional
        Step of central differences (instead of the analytic Jacobian), relative to each
        parameter's scale (:func:`fisher_information`).
    observation : Observation, optional
        What is measured (a dataset's ``observed``): its rows and weights; every entry
        of the operator's points and times by default.
    error : RowError, optional
        An approximation-error model on the observation's rows
        (``dataset.model_error.on(observation, noise)``): the bound of the error-inclusive
        model.

    Returns
    -------
    CramerRao
    """
    theta = _as_array(operator, theta)
    return _bounds(theta, operator.parameters,
                   fisher_information(operator, theta, noise, step, observation, error))


def van_trees(operator: ForwardOperator, noise: Mapping[str, float], priors,
              draws: np.ndarray) -> CramerRao:
    """Bayesian (Van Trees) bound: (E_prior[I(theta)] + I_prior)^-1.

    Parameters
    ----------
    operator, noise
        As for :func:`cramer_rao`.
    priors : Priors or mapping
        The priors of the free parameters; each density must vanish on the
        boundary of its support (normal, log-normal). A uniform, log-uniform or
        truncated-normal prior is refused: the inequality does not hold for it.
    draws : ndarray, shape (n, k)
        Draws from ``priors``; the expected Fisher information is their mean.

    Returns
    -------
    CramerRao
        With ``theta`` the mean of the draws; ``crlb`` is the Van Trees bound and
        ``information_by_modality["prior"]`` the priors' Fisher information.
    """
    from ..posterior.priors import Priors

    if not isinstance(priors, Priors):
        priors = Priors(priors)
    priors = priors.ordered(operator.parameters)
    P = priors.information()  # refuses a prior the bound does not hold for, before any work
    draws = np.atleast_2d(np.asarray(draws, dtype=float))
    k = len(operator.parameters)
    if draws.shape[1] != k or len(draws) == 0:
        raise ValueError(f"`draws` must have shape (n, {k}), but got {draws.shape}")
    parts = {m: np.zeros((k, k)) for m in MODALITIES}
    for t in draws:
        for m, v in fisher_information(operator, t, noise).items():
            parts[m] += v / len(draws)
    parts["prior"] = P
    return _bounds(draws.mean(axis=0), operator.parameters, parts)


def _as_array(operator: ForwardOperator, theta) -> np.ndarray:
    if isinstance(theta, Mapping):
        missing = [p for p in operator.parameters if p not in theta]
        if missing:
            raise ValueError(f"`theta` lacks {missing[0]!r} (free: {operator.parameters})")
        theta = [theta[p] for p in operator.parameters]
    arr = np.atleast_1d(np.asarray(theta, dtype=float))
    if arr.shape != (len(operator.parameters),) or not np.all(np.isfinite(arr)):
        raise ValueError(f"`theta` must hold {len(operator.parameters)} finite values "
                         f"{operator.parameters}, but got {theta}")
    return arr
