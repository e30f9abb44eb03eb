r"""The reduced-order forward operator: certified, numba-accelerated, cached.

Online, for theta = (G_s, alpha): EIM coefficients c(alpha) from the field at
a few magic points, A_r = A_base + (G_s - G_0) sum_m c_m A_m (r x r, SPD),
one Cholesky factorization, the reduced states z = (a, b_1, ...) and the
measurements as fixed linear maps of z (see :mod:`bayesart.reduced.offline`).
The Gaussian misfit is a quadratic form in z, so the data are projected once
and each log-likelihood costs O(r^2), whatever the number of points.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np

from ..cache import build_lock, cache_dir, load_npz, save_npz
from ..operators.full import PARAMETERS, FullOrderOperator, parse_theta
from ..operators.measurements import Measurements
from ..scene import Scene
from .offline import DEFAULT_BOX, build_offline

__all__ = ["ErrorBound", "ReducedOperator"]

ROM_VERSION = "3"  # 2: mesh derivative at fixed points; 3: the wall-velocity terms' rates
# velocity map compression: truncation over the wall-driven velocity ||M W|| on the training
# set (the base flow v0 is exact and much larger; the parameters act only through M W)
OUTPUT_TOL = 1e-7
CANCELLATION = 1e-8  # misfits below this fraction of ||y||^2 are summed over the entries


@dataclass(frozen=True)
class ErrorBound:
    """A-posteriori error bound (energy) and estimates (outputs) of one reduced evaluation.

    What is rigorous and what is estimated:

    - the energy error of the unit-load state ``a`` is bounded rigorously: the
      residual's dual norm (exact, from the Gram matrix of its affine pieces), the
      EIM error of the field (its largest value over the trained range of alpha;
      outside that range :meth:`ReducedOperator.error_bound` refuses) and the
      coercivity lower bound min(1, G_s / G_0);
    - the correction states add gamma times that error, with gamma from 15 power
      iterations (a Ritz value: it converges from below), an estimate;
    - the output errors multiply by the norms of the output maps: sigma_u from a
      Lanczos Ritz value (from below), the mesh-derivative velocity map's norm from
      the largest ratio seen on the basis vectors, the viscous correction's norm ten
      times the largest value seen. So ``displacement`` and ``velocity`` are error
      *estimators*, checked against the full-order operator (``bayesart bench``:
      ``error_bound_min_ratio``), not certificates.

    Attributes
    ----------
    displacement, velocity : float
        Estimates of ||y_full - y_reduced|| / ||y_reduced|| of the displacement and
        the velocity at the points (all times; velocity 0 without points).
    energy : float
        Rigorous bound on the energy-norm error of the unit-load displacement ``a``,
        relative to its norm.
    coercivity : float
        The coercivity lower bound min_x G(x; theta) / G_ref(x) used.
    estimated : tuple of str
        The ingredients that are estimates, not bounds.
    """

    displacement: float
    velocity: float
    energy: float
    coercivity: float
    estimated: tuple[str, ...] = ("sigma_u (Lanczos)", "gamma (power iteration)",
                                  "sigma_v of the mesh derivative (ratio on the basis)",
                                  "viscous correction norm (10 x largest seen)")


class ReducedOperator:
    """Predicted measurements by the reduced-order model; build with :meth:`build`.

    Same interface as :class:`~bayesart.operators.FullOrderOperator` (``predict``,
    ``parameters``, ``times``, the points), plus :meth:`jacobian`,
    :meth:`error_bound`, :meth:`log_likelihood` and :meth:`residual`.
    """

    def __init__(self, scene: Scene, parameters: Sequence[str], arrays: Mapping[str, np.ndarray],
                 report: dict | None = None, backend: str = "numba"):
        if backend not in ("numba", "numpy"):
            raise ValueError(f"`backend` must be 'numba' or 'numpy', but got {backend!r}")
        self.scene, self.parameters, self.backend = scene, tuple(parameters), backend
        self.report = dict(report or {})
        a = {k: np.asarray(v) for k, v in arrays.items()}
        self._a = a
        self.times = a["times"]
        self.displacement_points = a["displacement_points"].T
        self.velocity_points = a["velocity_points"].T
        self.n_displacement = self.displacement_points.shape[1]
        self.n_velocity = self.velocity_points.shape[1]
        self.unit2 = scene.unit**2
        self.G_0 = float(a["G_0"])
        g = scene.values["wall.shear_modulus"]
        self._fixed = {"G_s": g["G_s"], "alpha": g["alpha"]}
        self._alpha_free = "alpha" in self.parameters
        self.A_base = np.ascontiguousarray(a["A_base"])
        self.A_terms = np.ascontiguousarray(a["A_terms"])
        self._A_packed = _pack_lower(self.A_terms)  # the numba kernels' form of the terms
        self.f = np.ascontiguousarray(a["f"])
        self.P = np.ascontiguousarray(a["P"])
        self.Cu = np.ascontiguousarray(a["Cu"])
        self.disp_coef = a["disp_coef"]  # (n_states, p)
        self.vel_coef = a["vel_coef"]  # (n_maps, n_states, p)
        self.M = np.ascontiguousarray(a["M"]) if "M" in a else np.zeros((0, 0, self.size))
        self.v0 = a["v0"]
        self._eim_B, self._eim_d2 = a["eim_B"], a["eim_d2"]
        if not self._alpha_free:  # exp(-alpha * 0) = 1: the same kernel gives c = G_s - G_0
            self._eim_B, self._eim_d2 = np.ones((1, 1)), np.zeros(1)
        self._eim_B = np.ascontiguousarray(self._eim_B, dtype=float)
        self._eim_d2 = np.ascontiguousarray(self._eim_d2, dtype=float)
        self._gs_col = self.parameters.index("G_s") if "G_s" in self.parameters else -1
        self._alpha_col = self.parameters.index("alpha") if self._alpha_free else -1
        # velocity = v0 w^T + [M_0 | M_1 | ...] [Z c_0; Z c_1; ...] (compressed in _output_maps)
        n_maps = len(self.M)
        self._M_stack = np.ascontiguousarray(
            np.concatenate(list(self.M), axis=1) if n_maps else np.zeros((0, 0)))
        self._vel_coef = np.ascontiguousarray(self.vel_coef, dtype=float) if n_maps else \
            np.zeros((0, self.disp_coef.shape[0], len(self.times)))
        self._v0w = np.ascontiguousarray(np.outer(self.v0, a["w"])) if self.n_velocity else \
            np.zeros((0, len(self.times)))
        self._disp_coef = np.ascontiguousarray(self.disp_coef, dtype=float)
        self._projection: tuple | None = None
        self._maps: tuple | None = None

    # --- construction --------------------------------------------------------------
    @classmethod
    def build(cls, scene: Scene, parameters: Sequence[str] = PARAMETERS,
              box: Mapping[str, tuple[float, float]] | None = None, tol: float = 1e-6,
              cache: bool = True, progress: Callable[[str], None] | None = None,
              **options) -> ReducedOperator:
        """Build the reduced operator of ``scene`` (or load it from the cache).

        Parameters
        ----------
        scene : Scene
        parameters : sequence of str
            Free parameters, a subset of ``("G_s", "alpha")``.
        box : mapping, optional
            Bounds of each free parameter (Pa; per length_unit^2); by default
            G_s in [3e6, 1.5e7], alpha in [0.2, 10].
        tol : float
            Target of the greedy: bound on the relative energy error of the
            displacement over the training grid.
        cache : bool
            Load from and save to the cache (``$BAYESART_CACHE/reduced``).
        progress : callable, optional
            Receives one line of text per greedy step.
        **options
            ``max_size``, ``n_train`` of :func:`~bayesart.reduced.offline.build_offline`.
        """
        parameters = tuple(parameters)
        unknown = [p for p in parameters if p not in PARAMETERS]
        if unknown or not parameters or len(set(parameters)) != len(parameters):
            raise ValueError(f"`parameters` must be distinct names from {PARAMETERS}, "
                             f"but got {parameters}")
        box = _check_box(parameters, box)
        if not 0 < tol < 1:
            raise ValueError(f"`tol` must be in (0, 1), but got {tol}")
        bad = sorted(set(options) - {"max_size", "n_train"})
        if bad:
            raise ValueError(f"unknown option {bad[0]!r}; allowed: 'max_size', 'n_train'")
        key = _cache_key(scene, parameters, box, tol, options)
        path = cache_dir("reduced") / f"{scene.name}-{key}.npz"
        if not cache:
            return cls._build(scene, parameters, box, tol, progress, options, None)
        rom = cls._load(scene, parameters, path)
        if rom is not None:
            return rom
        with build_lock(path):  # one process builds, the others wait and load
            rom = cls._load(scene, parameters, path)
            if rom is not None:
                return rom
            return cls._build(scene, parameters, box, tol, progress, options, path)

    @classmethod
    def _load(cls, scene: Scene, parameters: tuple, path: Path) -> ReducedOperator | None:
        start = time.perf_counter()
        arrays = load_npz(path)
        if arrays is None or str(arrays.get("version", "")) != ROM_VERSION:
            return None
        report = {k[7:]: float(v) for k, v in arrays.items() if k.startswith("report_")}
        report["cached_load_s"] = time.perf_counter() - start
        report["cache_file"] = str(path)
        return cls(scene, parameters, arrays, report)

    @classmethod
    def _build(cls, scene: Scene, parameters: tuple, box, tol: float, progress, options,
               path: Path | None) -> ReducedOperator:
        op = FullOrderOperator(scene, parameters)
        result = build_offline(op, box, tol, progress=progress, **options)
        arrays = dict(result.arrays)
        arrays["version"] = np.array(ROM_VERSION)
        for k, v in result.report.items():
            arrays[f"report_{k}"] = np.array(float(v))
        if path is not None:
            save_npz(path, arrays)
        report = dict(result.report, cache_file=str(path) if path is not None else None)
        rom = cls(scene, parameters, arrays, report)
        rom._full_order = op
        return rom

    def __getstate__(self) -> dict:
        """Pickled state: the arrays only (a process receiving it rebuilds nothing).

        The full-order operator a fresh build keeps (its factorizations cannot be
        pickled) and the projected data are left behind; the full-order operator is
        set up again on first use of :attr:`full_order` in the receiving process.
        The compressed output maps travel, so a view keeps its rows exactly.
        """
        state = self.__dict__.copy()
        state["_full_order"] = None
        state["_projection"] = None
        return state

    @property
    def full_order(self) -> FullOrderOperator:
        """The full-order operator of the same scene (built on first use after a cached load)."""
        if getattr(self, "_full_order", None) is None:
            self._full_order = FullOrderOperator(self.scene, self.parameters)
        return self._full_order

    def truncated(self, size: int | None = None, eim_terms: int | None = None
                  ) -> ReducedOperator:
        """The reduced operator on the first ``size`` basis vectors and ``eim_terms`` EIM terms.

        The greedy basis and the EIM are hierarchical, so this is exactly the
        operator an earlier greedy step (and a shorter EIM) would have given; it
        is the cheap end of the fidelity ladder. With fewer EIM terms the error
        bound is not certified and :meth:`error_bound` refuses.
        """
        R, Q = self.size, self.n_terms
        size = R if size is None else int(size)
        q = Q if eim_terms is None else int(eim_terms)
        if not 1 <= size <= R:
            raise ValueError(f"`size` must be in [1, {R}], but got {size}")
        if not 1 <= q <= Q or (q != Q and not self._alpha_free):
            raise ValueError(f"`eim_terms` must be in [1, {Q}] (alpha free) or {Q}, but got {q}")
        a = dict(self._a)
        r = size
        a["A_base"] = a["A_base"][:r, :r]
        a["A_terms"] = a["A_terms"][:q, :r, :r]
        a["f"] = a["f"][:r]
        a["P"] = a["P"][:, :r, :r]
        a["Cu"] = a["Cu"][:, :r]
        if "M" in a:
            a["M"] = a["M"][:, :, :r]
        a["V"] = a["V"][:, :r]
        if self._alpha_free:
            a["eim_B"], a["eim_d2"] = a["eim_B"][:q, :q], a["eim_d2"][:q]
        # Gram matrix ordered [f | K_0 V | K_1 V ... | P_0 V | ...]: keep the kept pieces
        keep = [0]
        for k in range(1 + q):
            keep += list(range(1 + k * R, 1 + k * R + r))
        start = 1 + (1 + Q) * R
        for i in range(len(a["P"])):
            keep += list(range(start + i * R, start + i * R + r))
        a["gram"] = a["gram"][np.ix_(keep, keep)]
        if q != Q:
            a["eim_error"] = np.array(np.nan)
        report = dict(self.report, basis_size=r, eim_terms=q if self._alpha_free else 0)
        return type(self)(self.scene, self.parameters, a, report, self.backend)

    def at_displacement_points(self, points: np.ndarray) -> ReducedOperator:
        """The same reduced operator observing the displacement at other ``points`` (n, 3; m).

        The basis is kept and only the observation rows C_u V are rebuilt (it
        needs the full-order solid, set up on first use). The displacement bound
        is not certified at the new points (its output norm is not recomputed):
        :meth:`error_bound` refuses.
        """
        from ..measure import observation_matrix

        pts = np.asarray(points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
            raise ValueError(f"`points` must be finite with shape (n, 3), but got {pts.shape}")
        solid = self.full_order.solid
        C = observation_matrix(solid.spaces.u, pts.T, what="displacement point")
        a = dict(self._a)
        a["Cu"] = np.ascontiguousarray(C.tocsr()[:, solid.free] @ a["V"])
        a["displacement_points"] = pts
        a["sigma_u"] = np.array(np.nan)
        rom = type(self)(self.scene, self.parameters, a, dict(self.report), self.backend)
        rom._full_order = self._full_order
        return rom

    def observing(self, displacement=None, velocity=None, times=None) -> ReducedOperator:
        """The same reduced operator observing only some of its points (and times).

        Parameters
        ----------
        displacement, velocity : array_like of int, optional
            Indices of the displacement and velocity points kept (all when None).
        times : array_like of int, optional
            Indices of the time instants kept (all when None).

        The rows of the output maps are selected, nothing is recomputed. The
        error bound stays certified: the norm of a map's rows is at most the
        norm of the whole map.
        """
        from ..operators.measurements import _indices, _time_indices

        a = dict(self._a)
        du = _indices(displacement, self.n_displacement, "displacement")
        dv = _indices(velocity, self.n_velocity, "velocity")
        dt = _time_indices(times, len(self.times))
        a["times"] = a["times"][dt]
        if "w" in a:
            a["w"] = a["w"][dt]
        a["disp_coef"] = a["disp_coef"][:, dt]
        a["vel_coef"] = a["vel_coef"][..., dt]
        rows_u = (3 * du[:, None] + np.arange(3)).ravel()
        rows_v = (3 * dv[:, None] + np.arange(3)).ravel()
        a["Cu"] = a["Cu"][rows_u]
        a["displacement_points"] = a["displacement_points"][du]
        a["velocity_points"] = a["velocity_points"][dv]
        if self.n_velocity:
            a["v0"] = a["v0"][rows_v]
            if "M" in a:
                a["M"] = a["M"][:, rows_v]
        rom = type(self)(self.scene, self.parameters, a, dict(self.report), self.backend)
        rom._full_order = getattr(self, "_full_order", None)
        # the rows of the compressed maps: the same values as this operator's; its truncation
        # (computed in the bound from R and U_k) bounds the rows' truncation
        (Mu, Pu, Ru, Uu), (Mv, Pv, Rv, Uv) = self._output_maps()
        rom._maps = ((np.ascontiguousarray(Mu[rows_u]), Pu, Ru, Uu),
                     (np.ascontiguousarray(Mv[rows_v]) if len(Mv) else Mv, Pv, Rv, Uv))
        return rom

    # --- sizes ---------------------------------------------------------------------
    @property
    def size(self) -> int:
        """Reduced basis size r."""
        return len(self.f)

    @property
    def box(self) -> dict[str, tuple[float, float]]:
        """Bounds of each free parameter the operator was built (and certified) for."""
        T = self._a["training_theta"]
        return {k: (float(T[:, i].min()), float(T[:, i].max()))
                for i, k in enumerate(self.parameters)}

    @property
    def n_terms(self) -> int:
        """Number of theta-dependent affine terms (EIM terms, or 1 with alpha fixed)."""
        return len(self.A_terms)

    # --- the parameters ------------------------------------------------------------
    def _values(self, theta) -> tuple[float, float]:
        p = parse_theta(theta, self.parameters, self.scene)
        return p["G_s"], p["alpha"]

    def _eim(self, alpha: float) -> tuple[np.ndarray, np.ndarray]:
        """EIM coefficients e(alpha) and de/dalpha (alpha per length_unit^2)."""
        if not self._alpha_free:
            return np.ones(1), np.zeros(1)
        from scipy.linalg import solve_triangular

        g = np.exp(-(alpha / self.unit2) * self._eim_d2)
        e = solve_triangular(self._eim_B, g, lower=True, check_finite=False)
        de = solve_triangular(self._eim_B, -(self._eim_d2 / self.unit2) * g, lower=True,
                              check_finite=False)
        return e, de

    def _fast_values(self, theta) -> tuple[float, float]:
        """(G_s, alpha) of an array theta without the general parser when it is plainly valid."""
        if isinstance(theta, np.ndarray) and theta.shape == (len(self.parameters),) \
                and theta.dtype == np.float64:
            G_s = theta[self._gs_col] if self._gs_col >= 0 else self._fixed["G_s"]
            alpha = theta[self._alpha_col] if self._alpha_col >= 0 else self._fixed["alpha"]
            if G_s > 0 and alpha >= 0 and G_s < np.inf and alpha < np.inf:
                return float(G_s), float(alpha)
        return self._values(theta)

    def _coefficients(self, theta) -> tuple[np.ndarray, float]:
        G_s, alpha = self._fast_values(theta)
        c = np.empty(len(self._eim_d2))
        if self.backend == "numba":
            _eim_numba(G_s, alpha / self.unit2, self.G_0, self._eim_d2, self._eim_B, c)
        else:
            c[:] = _eim_numpy(G_s, alpha / self.unit2, self.G_0, self._eim_d2, self._eim_B)
        return c, G_s

    def _columns(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """G_s (Pa) and alpha (per m^2) of the rows of ``T``, checked."""
        n = len(T)
        cols = {k: T[:, i] for i, k in enumerate(self.parameters)}
        for k, v in cols.items():
            bad = ~np.isfinite(v) | ((v <= 0) if k == "G_s" else (v < 0))
            if np.any(bad):
                allowed = "(0, inf)" if k == "G_s" else "[0, inf)"
                raise ValueError(f"`theta[{k!r}]` must be finite and in {allowed}, but row "
                                 f"{int(np.argmax(bad))} has {v[bad][0]}")
        G_s = np.ascontiguousarray(cols.get("G_s", np.full(n, self._fixed["G_s"])), dtype=float)
        alpha = np.ascontiguousarray(cols.get("alpha", np.full(n, self._fixed["alpha"])),
                                     dtype=float) / self.unit2
        return G_s, alpha

    def _coefficients_batch(self, T: np.ndarray) -> np.ndarray:
        """Affine coefficients for the rows of ``T`` (free values), shape (n, n_terms)."""
        G_s, alpha = self._columns(T)
        n = len(T)
        if self.backend == "numba":
            return _eim_batch_numba(G_s, alpha, self.G_0, self._eim_d2, self._eim_B)
        return np.array([_eim_numpy(gs, al, self.G_0, self._eim_d2, self._eim_B)
                         for gs, al in zip(G_s, alpha, strict=True)]).reshape(n, -1)

    # --- online evaluation ---------------------------------------------------------
    def states(self, theta) -> np.ndarray:
        """Reduced states (a, b_1, ...) as columns, shape (r, n_states)."""
        c, _ = self._coefficients(theta)
        if self.backend == "numba":
            return _states_numba(self.A_base, self._A_packed, self.f, self.P, c)
        return _states_numpy(self.A_base, self.A_terms, self.f, self.P, c)

    def _stacked_states(self, Z: np.ndarray) -> np.ndarray:
        """W = [Z c_0; Z c_1; ...], the input of the stacked velocity map, shape (n_maps r, p)."""
        return np.concatenate([Z @ c for c in self._vel_coef], axis=0)

    def _output_maps(self) -> tuple[tuple, tuple]:
        """The displacement and velocity maps compressed to the outputs they reach.

        Built on first use, by :func:`_compress` of ``Cu`` with inputs ``Z d`` and of the
        stacked velocity map ``M`` with inputs ``W`` over the training set: each map
        becomes ``(Q U_k)(U_k^T R)``, with ``k`` the smallest for which the truncation
        ``||(I - U_k U_k^T) R Y||`` is at most ``OUTPUT_TOL`` of ``||M Y|| = ||R Y||`` at
        every training point (for the velocity, of the wall-driven part; the base flow
        ``v0`` is exact). :meth:`error_bound` adds that truncation exactly, and
        :meth:`jacobian` differentiates the same compressed maps.

        Returns
        -------
        displacement, velocity : tuple
            ``(Mk, Pk, R, Uk)`` of each map.
        """
        if self._maps is None:
            Zs = [self.states(t) for t in self._a["training_theta"]]
            p = len(self.times)
            disp = _compress(self.Cu, [Z @ self._disp_coef for Z in Zs], p)
            if self.n_velocity and self._M_stack.size:
                vel = _compress(self._M_stack, [self._stacked_states(Z) for Z in Zs], p)
            else:
                n_in = self._M_stack.shape[1] if self._M_stack.size else 0
                vel = (np.zeros((3 * self.n_velocity, 0)), np.zeros((0, n_in)),
                       np.zeros((0, 0)), np.zeros((0, 0)))
            self._maps = (disp, vel)
        return self._maps

    def _outputs(self, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        (Mu, Pu, _, _), (Mk, Pk, _, _) = self._output_maps()
        if self.backend == "numba":
            return _outputs_numba(np.ascontiguousarray(Z), Mu, Pu, self._disp_coef, Mk, Pk,
                                  self._vel_coef, self._v0w)
        return _outputs_numpy(Z, Mu, Pu, self._disp_coef, Mk, Pk, self._vel_coef, self._v0w)

    def predict(self, theta) -> Measurements:
        """Predicted displacement and velocity at the measurement points (SI)."""
        if self.backend == "numba":  # one compiled call: coefficients, system, states, outputs
            G_s, alpha = self._fast_values(theta)
            (Mu, Pu, _, _), (Mk, Pk, _, _) = self._output_maps()
            disp, vel = _predict_numba(G_s, alpha / self.unit2, self.G_0, self._eim_d2,
                                       self._eim_B, self.A_base, self._A_packed, self.f, self.P,
                                       Mu, Pu, self._disp_coef, Mk, Pk, self._vel_coef,
                                       self._v0w)
        else:
            disp, vel = self._outputs(self.states(theta))
        p = len(self.times)
        return Measurements(times=self.times, displacement=disp.reshape(-1, 3, p),
                            velocity=vel.reshape(-1, 3, p),
                            displacement_points=self.displacement_points.T,
                            velocity_points=self.velocity_points.T)

    def jacobian(self, theta) -> tuple[np.ndarray, np.ndarray]:
        """Derivatives of the predictions in the free parameters.

        Returns
        -------
        displacement : ndarray, shape (n_u, 3, p, k)
        velocity : ndarray, shape (n_v, 3, p, k)
            Per unit of each free parameter (Pa; per length_unit^2), in the
            order of ``parameters``.
        """
        G_s, alpha = self._values(theta)
        e, de = self._eim(alpha)
        c = (G_s - self.G_0) * e
        A = self.A_base + np.tensordot(c, self.A_terms, 1)
        L = np.linalg.cholesky(A)
        Z = _cho(L, np.column_stack([self.f] + [Pi @ _cho(L, self.f) for Pi in self.P]))
        a, b = Z[:, 0], Z[:, 1:]
        dc = {"G_s": e, "alpha": (G_s - self.G_0) * de}
        p = len(self.times)
        (Mu, Pu, _, _), (Mk, Pk, _, _) = self._output_maps()
        out_u, out_v = [], []
        for name in self.parameters:
            dA = np.tensordot(dc[name], self.A_terms, 1)
            da = -_cho(L, dA @ a)
            dZ = [da] + [_cho(L, self.P[i] @ da - dA @ b[:, i]) for i in range(b.shape[1])]
            du = Mu @ (Pu @ (np.column_stack(dZ) @ self.disp_coef))
            dv = np.zeros((3 * self.n_velocity, p))
            if len(Pk):  # the compressed velocity map of `predict`
                dv = Mk @ (Pk @ self._stacked_states(np.column_stack(dZ)))
            out_u.append(du.reshape(-1, 3, p))
            out_v.append(dv.reshape(-1, 3, p))
        return np.stack(out_u, axis=-1), np.stack(out_v, axis=-1)

    # --- certification -------------------------------------------------------------
    def error_bound(self, theta) -> ErrorBound:
        """A-posteriori bound and estimates of the reduced prediction (see :class:`ErrorBound`).

        The energy error of each state is bounded by its residual's dual norm
        (from the precomputed Gram matrix of the residual's affine pieces),
        plus the EIM error of the field, over the coercivity lower bound
        min(1, G_s / G_0); errors of the correction states add the propagated
        error of ``a``. The output bounds multiply by the norms of the output
        maps.
        """
        if not np.isfinite(float(self._a["sigma_u"])):
            raise ValueError("this operator observes displacement points it was not built for "
                             "(`at_displacement_points`): its error bound is not certified")
        if not np.isfinite(float(self._a["eim_error"])):
            raise ValueError("this operator keeps fewer EIM terms than were built "
                             "(`truncated`): its error bound is not certified")
        if self._alpha_free:  # the EIM error is known over the trained range only
            lo, hi = self.box["alpha"]
            a = float(np.atleast_1d(np.asarray(
                [theta[k] for k in self.parameters] if isinstance(theta, Mapping) else theta,
                dtype=float))[self._alpha_col])
            if not lo * (1 - 1e-12) <= a <= hi * (1 + 1e-12):
                raise ValueError(f"`theta['alpha']` = {a} lies outside [{lo}, {hi}], the range "
                                 "the EIM of this operator was trained on: no error bound there")
        c, G_s = self._coefficients(theta)
        Z = self.states(theta)
        r, ns = Z.shape
        gram = self._a["gram"]
        Q = 1 + len(c)
        cq = np.concatenate([[1.0], c])
        beta = min(1.0, G_s / self.G_0)
        eim = abs(G_s - self.G_0) / self.G_0 * float(self._a["eim_error"])
        gamma = self._a["gamma"]

        def residual_norm(wvec):
            return np.sqrt(max(float(wvec @ gram @ wvec), 0.0))

        n = gram.shape[0]
        w = np.zeros(n)
        w[0] = 1.0
        w[1:1 + Q * r] = -np.outer(cq, Z[:, 0]).ravel()
        delta = [(residual_norm(w) + eim * np.linalg.norm(Z[:, 0])) / beta]
        for i in range(ns - 1):
            w = np.zeros(n)
            w[1:1 + Q * r] = -np.outer(cq, Z[:, i + 1]).ravel()
            start = 1 + Q * r + i * r
            w[start:start + r] = Z[:, 0]
            delta.append((residual_norm(w) + eim * np.linalg.norm(Z[:, i + 1])
                          + gamma[i] * delta[0]) / beta)
        delta = np.array(delta)
        disp, vel = self._outputs(Z)
        (_, _, Ru, Uu), (_, _, R, Uk) = self._output_maps()
        eu = float(self._a["sigma_u"]) * np.abs(self.disp_coef).T @ delta  # per time
        RY = Ru @ (Z @ self._disp_coef)  # plus the compression's truncation, exactly
        eu = eu + np.linalg.norm(RY - Uu @ (Uu.T @ RY), axis=0)
        rel_u = float(np.linalg.norm(eu) / np.linalg.norm(disp)) if disp.size else 0.0
        rel_v = 0.0
        if self.n_velocity:
            sig = self._a["sigma_v"]
            ev = sum(sig[m] * np.abs(self.vel_coef[m]).T @ delta for m in range(len(self.M)))
            if len(R):  # plus the compression's truncation, exactly
                RW = R @ self._stacked_states(Z)
                ev = ev + np.linalg.norm(RW - Uk @ (Uk.T @ RW), axis=0)
            rel_v = float(np.linalg.norm(ev) / np.linalg.norm(vel))
        return ErrorBound(displacement=rel_u, velocity=rel_v,
                          energy=float(delta[0] / np.linalg.norm(Z[:, 0])), coercivity=beta)

    # --- likelihood ----------------------------------------------------------------
    def _project(self, data: Measurements) -> tuple:
        """Data-dependent pieces of the quadratic misfit (cached for the last data)."""
        if self._projection is not None and self._projection[0] is data:
            return self._projection[1]
        p = len(self.times)
        yu = np.asarray(data.displacement, dtype=float).reshape(-1, p)
        yv = np.asarray(data.velocity, dtype=float).reshape(-1, p)
        if yu.shape != (3 * self.n_displacement, p) or yv.shape != (3 * self.n_velocity, p):
            raise ValueError(
                f"`data` must hold displacement ({self.n_displacement}, 3, {p}) and velocity "
                f"({self.n_velocity}, 3, {p}), but got {np.shape(data.displacement)} and "
                f"{np.shape(data.velocity)}")
        ns = self.disp_coef.shape[0]
        r = self.size
        # the compressed maps of `predict` (C = Mk Pk), so that the misfit is predict's
        (Mu, Pu, _, _), (Mv, Pv, _, _) = self._output_maps()
        # displacement: y_j ~ sum_s coef[s, j] C z_s
        CtC = Pu.T @ (Mu.T @ Mu) @ Pu
        Hu = np.kron(self.disp_coef @ self.disp_coef.T, CtC)
        gu = ((Pu.T @ (Mu.T @ yu)) @ self.disp_coef.T).T.ravel()  # state-major
        cu = float(np.sum(yu**2))
        Hv = np.zeros((ns * r, ns * r))
        gv = np.zeros(ns * r)
        cv = 0.0
        if self.n_velocity:
            yv = yv - np.outer(self.v0, self._a["w"])
            cv = float(np.sum(yv**2))
            G = Mv.T @ Mv
            blocks = [Pv[:, m * r:(m + 1) * r] for m in range(len(self.M))]  # M_m = Mv P_m
            for m, Pm in enumerate(blocks):
                gv += ((Pm.T @ (Mv.T @ yv)) @ self.vel_coef[m].T).T.ravel()
                for m2, Pm2 in enumerate(blocks):
                    cross = self.vel_coef[m] @ self.vel_coef[m2].T  # (ns, ns)
                    Hv += np.kron(cross, Pm.T @ G @ Pm2)
        proj = (Hu, gu, cu, Hv, gv, cv, yu.size, yv.size)
        # both forms stacked for `sums_of_squares_batch`, and weighted forms by weights
        self._projection = (data, proj, (np.ascontiguousarray(np.stack([Hu, Hv])),
                                         np.ascontiguousarray(np.stack([gu, gv]))), {})
        return proj

    def _weighted_form(self, data: Measurements, wu: float, wv: float):
        """w_u H_u + w_v H_v and w_u g_u + w_v g_v for ``data`` (cached by the weights)."""
        Hu, gu, _, Hv, gv, _, _, _ = self._project(data)
        cache = self._projection[3]
        key = (wu, wv)
        if key not in cache:
            if len(cache) > 8:
                cache.clear()
            cache[key] = (np.ascontiguousarray(wu * Hu + wv * Hv),
                          np.ascontiguousarray(wu * gu + wv * gv))
        return cache[key]

    def _noise(self, noise) -> tuple[float, float]:
        if not isinstance(noise, Mapping) or set(noise) != {"displacement", "velocity"}:
            raise ValueError("`noise` must map 'displacement' and 'velocity' to variances "
                             f"(m^2, m^2/s^2), but got {noise!r}")
        s2u, s2v = float(noise["displacement"]), float(noise["velocity"])
        for k, v in (("displacement", s2u), ("velocity", s2v)):
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"`noise[{k!r}]` must be a positive finite variance, but got {v}")
        return s2u, s2v

    def sum_of_squares(self, theta, data: Measurements) -> tuple[float, float]:
        """||y - prediction||^2 of the displacement and of the velocity, in O(r^2).

        The projected form ||y||^2 - 2 g.z + z.H z loses digits to cancellation
        when the misfit is far below ||y||^2 (near noise-free data); below
        ``CANCELLATION`` ||y||^2 the sum is taken over the predicted entries instead.
        """
        Hu, gu, cu, Hv, gv, cv, _, _ = self._project(data)
        z = self.states(theta).T.ravel()
        su = cu - 2 * gu @ z + z @ Hu @ z
        sv = cv - 2 * gv @ z + z @ Hv @ z
        if su < CANCELLATION * cu or sv < CANCELLATION * cv:
            return self._direct_sums(theta, data)
        return float(su), float(sv)

    def _direct_sums(self, theta, data: Measurements) -> tuple[float, float]:
        pred = self.predict(np.asarray(theta, dtype=float))
        ru = np.asarray(data.displacement) - pred.displacement
        rv = np.asarray(data.velocity) - pred.velocity
        return float(np.sum(ru**2)), float(np.sum(rv**2))

    def log_likelihood(self, theta, data: Measurements, noise: Mapping[str, float]) -> float:
        """Gaussian log-likelihood of ``data`` with per-entry noise variances ``noise``."""
        s2u, s2v = self._noise(noise)
        su, sv = self.sum_of_squares(theta, data)
        *_, nu, nv = self._project(data)
        return -0.5 * (su / s2u + sv / s2v + nu * np.log(2 * np.pi * s2u)
                       + nv * np.log(2 * np.pi * s2v))

    def log_likelihood_batch(self, thetas, data: Measurements, noise: Mapping[str, float]
                             ) -> np.ndarray:
        """:meth:`log_likelihood` for many theta at once (rows), one numba call."""
        s2u, s2v = self._noise(noise)
        Hu, gu, cu, Hv, gv, cv, nu, nv = self._project(data)
        T = self._rows(thetas)
        H, g = self._weighted_form(data, 1.0 / s2u, 1.0 / s2v)
        const = -0.5 * (cu / s2u + cv / s2v + nu * np.log(2 * np.pi * s2u)
                        + nv * np.log(2 * np.pi * s2v))
        return const - 0.5 * self._quadratic_batch(T, H, g)

    def weighted_sum_of_squares_batch(self, thetas, data: Measurements,
                                      weights: tuple[float, float]) -> np.ndarray:
        """w_u ||y_u - a_u||^2 + w_v ||y_v - a_v||^2 for the rows of ``thetas``, one numba call."""
        Hu, gu, cu, Hv, gv, cv, _, _ = self._project(data)
        wu, wv = (float(w) for w in weights)
        T = self._rows(thetas)
        total = wu * cu + wv * cv
        out = self._quadratic_batch(T, *self._weighted_form(data, wu, wv)) + total
        for i in np.flatnonzero(out < CANCELLATION * total):  # see `sum_of_squares`
            su, sv = self._direct_sums(T[i], data)
            out[i] = wu * su + wv * sv
        return out

    def _rows(self, thetas) -> np.ndarray:
        T = np.atleast_2d(np.asarray(thetas, dtype=float))
        if T.ndim != 2 or T.shape[1] != len(self.parameters):
            raise ValueError(f"`thetas` must have shape (n, {len(self.parameters)}), "
                             f"but got {np.shape(thetas)}")
        return T

    def _quadratic_batch(self, T, H, g) -> np.ndarray:
        """z^T H z - 2 g^T z for the states z of each row of T (H, g: one form, or stacked)."""
        single = np.ndim(g) == 1
        H = np.ascontiguousarray(H[None] if single else H)
        g = np.ascontiguousarray(g[None] if single else g)
        if self.backend == "numpy":
            C = self._coefficients_batch(T)
            out = _quadratic_batch_numpy(self.A_base, self.A_terms, self.f, self.P, C, H, g)
        else:
            G_s, alpha = self._columns(T)
            out = _quadratic_batch_numba(G_s, alpha, self.G_0, self._eim_d2, self._eim_B,
                                         self.A_base, self._A_packed, self.f, self.P, H, g)
        return out[:, 0] if single else out

    def sums_of_squares_batch(self, thetas, data: Measurements) -> np.ndarray:
        """||y_u - a_u||^2 and ||y_v - a_v||^2 for each row of ``thetas``: shape (n, 2).

        One states computation per row serves both (one numba call).
        """
        Hu, gu, cu, Hv, gv, cv, _, _ = self._project(data)
        T = self._rows(thetas)
        out = self._quadratic_batch(T, *self._projection[2]) + [cu, cv]
        small = np.flatnonzero((out[:, 0] < CANCELLATION * cu) | (out[:, 1] < CANCELLATION * cv))
        for i in small:  # see `sum_of_squares`
            out[i] = self._direct_sums(T[i], data)
        return out

    def residual(self, theta, data: Measurements) -> np.ndarray:
        """Data minus prediction, all entries (displacements first), for least squares."""
        pred = self.predict(theta)
        return np.concatenate([(np.asarray(data.displacement) - pred.displacement).ravel(),
                               (np.asarray(data.velocity) - pred.velocity).ravel()])


def _check_box(parameters, box) -> dict[str, tuple[float, float]]:
    box = dict(DEFAULT_BOX if box is None else box)
    out = {}
    for k in parameters:
        if k not in box:
            raise ValueError(f"`box` needs bounds for {k!r}, but has {sorted(box)}")
        lo, hi = (float(x) for x in box[k])
        if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo < hi):
            raise ValueError(f"`box[{k!r}]` must be 0 < low < high < inf, but got {box[k]}")
        out[k] = (lo, hi)
    return out


def _cache_key(scene: Scene, parameters, box, tol, options) -> str:
    values = {k: dict(v) for k, v in scene.values.items()}
    values["measurements"] = {k: v for k, v in values["measurements"].items()
                              if not k.startswith("snr")}
    extra = {"parameters": parameters, "box": box, "tol": tol, "options": options,
             "version": ROM_VERSION, "free_values_ignored": True}
    for k in parameters:  # the free parameters' scene values do not enter the ROM
        values["wall.shear_modulus"] = {**values["wall.shear_modulus"], k: None}
    files = [values["measurements"].get(k) for k in ("velocity_points_file",
                                                     "displacement_points_file")]
    extra["point_files"] = [_file_digest(f) for f in files]
    import hashlib
    import json

    blob = json.dumps([values, extra], sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _file_digest(path) -> str | None:
    if path is None:
        return None
    import hashlib
    from pathlib import Path

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def _cho(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    from scipy.linalg import solve_triangular

    y = solve_triangular(L, b, lower=True, check_finite=False)
    return solve_triangular(L.T, y, lower=False, check_finite=False)


# --- kernels: NumPy reference and numba twins ------------------------------------------
def _eim_numpy(G_s, alpha, G_0, d2, B):
    """Affine coefficients (G_s - G_0) B^-1 exp(-alpha d2) (alpha per m^2; B lower triangular)."""
    from scipy.linalg import solve_triangular

    return (G_s - G_0) * solve_triangular(B, np.exp(-alpha * d2), lower=True, check_finite=False)


@numba.njit(cache=True)
def _eim_numba(G_s, alpha, G_0, d2, B, out):
    Q = d2.shape[0]
    for i in range(Q):
        s = np.exp(-alpha * d2[i])
        for k in range(i):
            s -= B[i, k] * out[k]
        out[i] = s / B[i, i]
    for i in range(Q):
        out[i] *= G_s - G_0


@numba.njit(cache=True)
def _eim_batch_numba(G_s, alpha, G_0, d2, B):
    C = np.empty((G_s.shape[0], d2.shape[0]))
    for n in range(G_s.shape[0]):
        _eim_numba(G_s[n], alpha[n], G_0, d2, B, C[n])
    return C


def _compress(M: np.ndarray, Ys: list[np.ndarray], p: int) -> tuple:
    """A map ``M`` compressed to the outputs it reaches from the inputs ``Ys``.

    ``M = Q R``, and ``U`` holds the left singular vectors of ``[R Y_1, R Y_2, ...]``;
    the map ``(Q U_k)(U_k^T R)`` keeps the smallest ``k`` whose truncation is at most
    ``OUTPUT_TOL`` of ``||R Y_i||`` for every ``i`` (``Y_i`` of ``p`` columns).
    Returns ``(Q U_k, U_k^T R, R, U_k)``.
    """
    Q, R = np.linalg.qr(M)
    RY = np.concatenate([R @ Y for Y in Ys], axis=1)
    U, _, _ = np.linalg.svd(RY, full_matrices=False)  # R Y = U U^T R Y over the training set
    C2 = (U.T @ RY) ** 2
    # squared truncation of each training point for k = 0, 1, ...: the trailing
    # coefficients' sum (no cancellation)
    tail = np.vstack([np.cumsum(C2[::-1], axis=0)[::-1], np.zeros(RY.shape[1])])
    tail = tail.reshape(len(tail), -1, p).sum(axis=2)
    ok = np.all(tail <= OUTPUT_TOL**2 * tail[0], axis=1)
    k = int(np.argmax(ok)) if np.any(ok) else U.shape[1]
    Uk = np.ascontiguousarray(U[:, :k])
    return np.ascontiguousarray(Q @ Uk), np.ascontiguousarray(Uk.T @ R), R, Uk


def _outputs_numpy(Z, Mu, Pu, disp_coef, Mk, Pk, vel_coef, v0w):
    disp = Mu @ (Pu @ (Z @ disp_coef))
    if len(v0w) == 0 or Mk.shape[1] == 0:
        return disp, v0w.copy()
    W = np.concatenate([Z @ c for c in vel_coef], axis=0)
    return disp, v0w + Mk @ (Pk @ W)


@numba.njit(cache=True)
def _outputs_numba(Z, Mu, Pu, disp_coef, Mk, Pk, vel_coef, v0w):
    disp = Mu @ (Pu @ (Z @ disp_coef))
    vel = v0w.copy()
    if v0w.shape[0] == 0 or Mk.shape[1] == 0:
        return disp, vel
    r = Z.shape[0]
    n_maps = vel_coef.shape[0]
    W = np.empty((n_maps * r, v0w.shape[1]))
    for m in range(n_maps):
        W[m * r:(m + 1) * r] = Z @ vel_coef[m]
    vel += Mk @ (Pk @ W)
    return disp, vel


def _states_numpy(A_base, A_terms, f, P, c):
    A = A_base + np.tensordot(c, A_terms, 1)
    L = np.linalg.cholesky(A)
    a = _cho(L, f)
    if len(P) == 0:
        return a[:, None]
    return np.column_stack([a, _cho(L, np.column_stack([Pi @ a for Pi in P]))])


def _pack_lower(A_terms: np.ndarray) -> np.ndarray:
    """The lower triangles of symmetric terms, row by row: shape (n_terms, r (r + 1) / 2)."""
    i, j = np.tril_indices(A_terms.shape[1])
    return np.ascontiguousarray(A_terms[:, i, j])


@numba.njit(cache=True)
def _unpack_symmetric(A_base, v):
    """A_base + the symmetric matrix whose lower triangle is ``v`` (row by row)."""
    r = A_base.shape[0]
    A = np.empty((r, r))
    k = 0
    for i in range(r):
        for j in range(i + 1):
            x = A_base[i, j] + v[k]
            A[i, j] = x
            A[j, i] = x
            k += 1
    return A


@numba.njit(cache=True)
def _states_numba(A_base, A_packed, f, P, c):
    # one matrix-vector product over the packed terms reads half the data of a full sum
    return _states_from_matrix(_unpack_symmetric(A_base, c @ A_packed), f, P)


@numba.njit(cache=True)
def _states_from_matrix(A, f, P):
    r = f.shape[0]
    L = np.ascontiguousarray(np.linalg.cholesky(A))  # LAPACK; raises if not positive definite
    ns = P.shape[0] + 1
    Z = np.empty((r, ns))
    Z[:, 0] = _cho_numba(L, f)
    for s in range(1, ns):
        Z[:, s] = _cho_numba(L, P[s - 1] @ np.ascontiguousarray(Z[:, 0]))
    return Z


@numba.njit(cache=True)
def _cho_numba(L, b):
    n = b.shape[0]
    y = np.empty(n)
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    x = np.empty(n)
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return x


@numba.njit(cache=True)
def _predict_numba(G_s, alpha, G_0, d2, B, A_base, A_packed, f, P, Mu, Pu, disp_coef, Mk, Pk,
                   vel_coef, v0w):
    c = np.empty(d2.shape[0])
    _eim_numba(G_s, alpha, G_0, d2, B, c)
    Z = _states_numba(A_base, A_packed, f, P, c)
    return _outputs_numba(Z, Mu, Pu, disp_coef, Mk, Pk, vel_coef, v0w)


def _quadratic_batch_numpy(A_base, A_terms, f, P, C, H, g):
    """z^T H_m z - 2 g_m^T z for each row of C (states z) and each form m: shape (n, m)."""
    out = np.empty((len(C), len(H)))
    for n, c in enumerate(C):
        z = _states_numpy(A_base, A_terms, f, P, c).T.ravel()
        for m in range(len(H)):
            out[n, m] = z @ H[m] @ z - 2 * g[m] @ z
    return out


@numba.njit(cache=True)
def _quadratic_batch_numba(G_s, alpha, G_0, d2, B, A_base, A_packed, f, P, H, g):
    n_theta = G_s.shape[0]
    n_forms = H.shape[0]
    out = np.empty((n_theta, n_forms))
    C = np.empty((n_theta, d2.shape[0]))
    for n in range(n_theta):
        _eim_numba(G_s[n], alpha[n], G_0, d2, B, C[n])
    V = C @ A_packed  # all the systems in one matrix product
    for n in range(n_theta):
        Z = _states_from_matrix(_unpack_symmetric(A_base, np.ascontiguousarray(V[n])), f, P)
        z = Z.T.copy().ravel()
        for m in range(n_forms):
            out[n, m] = z @ (H[m] @ z) - 2.0 * (g[m] @ z)
    return out
