r"""The reduced-order forward operator: certified, numba-accelerated, cached.

Online, for theta = (G_s, alpha): EIM coefficients c(alpha) from the field at
a few magic points, A_r = A_base + (G_s - G_0) sum_m c_m A_m (r x r, SPD), one Cholesky
factorization, the reduced states z = (a, b_1, ...) and the measurements as fixed linear
maps of z (see :mod:`bayesart.reduced.offline`). The Gaussian misfit is a quadratic form
in z: the data are projected once, a log-likelihood costs O(r^2) whatever the points.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np

from ..cache import build_lock
from ..measure import observation_matrix
from ..measure.measurements import Measurements, point_indices, time_indices
from ..measure.observation import Observation
from ..operators.full import FullOrderOperator
from ..operators.protocol import (
    DEFAULT_PARAMETERS,
    PARAMETERS,
    Theta,
    check_box,
    check_inside,
    parse_theta,
    theta_rows,
)
from ..scene import Scene
from ..scene.parameters import centre
from .basis import ReducedBasis
from .bound import ErrorBound, error_bound
from .coefficients import SPOT_PARAMETERS, SpotCoefficients
from .kernels import KERNELS, OutputMaps, cho, compress
from .offline import BUILD_DEFAULTS, DEFAULT_BOX, REDUCED_PARAMETERS, build_offline
from .projection import ReducedProjection
from .store import (
    cache_paths,
    covering_basis,
    family_key,
    load_parts,
    outputs_at_new_points,
    outputs_path_of,
    save_parts,
)

__all__ = ["ErrorBound", "ReducedOperator"]



class ReducedOperator:
    """Predicted measurements by the reduced-order model; build with :meth:`build`.

    A :class:`~bayesart.operators.protocol.ForwardOperator` (``predict``, ``parameters``,
    ``times``, the points) that also has a Jacobian, a box, an error bound and the
    projected misfit of a dataset (:meth:`project`, used through
    :class:`~bayesart.likelihood.GaussianMisfit`). ``backend`` picks the online
    kernels: ``"numba"`` or their NumPy reference, ``"numpy"``.
    """

    def __init__(self, scene: Scene, parameters: Sequence[str],
                 basis: ReducedBasis | Mapping[str, np.ndarray], report: dict | None = None,
                 backend: str = "numba"):
        if backend not in ("numba", "numpy"):
            raise ValueError(f"`backend` must be 'numba' or 'numpy', but got {backend!r}")
        self.scene, self.parameters, self.backend = scene, tuple(parameters), backend
        self.report = dict(report or {})
        b = basis if isinstance(basis, ReducedBasis) else ReducedBasis.from_arrays(basis)
        self.basis = b
        self.times = b.times
        self.displacement_points = b.displacement_points
        self.velocity_points = b.velocity_points
        self.n_displacement = len(self.displacement_points)
        self.n_velocity = len(self.velocity_points)
        self.unit2 = scene.unit**2
        self.G_0 = b.G_0  # the reference modulus of the wall (the energy inner product's)
        self._fixed = scene.parameter_values
        self._field_free = any(k in SPOT_PARAMETERS for k in self.parameters)
        # the six parameters of a row in SI from the scene's units, and the fixed values
        self._si = np.array([1.0, 1 / self.unit2, scene.unit, 1.0, scene.unit, 1.0])
        self._row = np.array([self._fixed[k] for k in PARAMETERS]) * self._si
        self._cols = np.array([PARAMETERS.index(k) for k in self.parameters])
        self.A_base = np.ascontiguousarray(b.A_base)
        self.A_terms = np.ascontiguousarray(b.A_terms)
        self.f = np.ascontiguousarray(b.f)
        self.P = np.ascontiguousarray(b.P)
        self.Cu = np.ascontiguousarray(b.Cu)
        self.disp_coef = b.disp_coef  # (n_states, p)
        self.vel_coef = b.vel_coef  # (n_maps, n_states, p)
        self.M = np.ascontiguousarray(b.M)
        self.v0 = b.v0
        # a fixed field is one exact term: g(x0) = 1 at the "magic point" x0
        self.coef = SpotCoefficients(
            B=b.eim_B if self._field_free else np.ones((1, 1)),
            x=b.eim_x if self._field_free else centre(*self._row[[4, 3, 2]])[None],
            wall_term="G_0" in self.parameters)
        # velocity = v0 w^T + [M_0 | M_1 | ...] [Z c_0; Z c_1; ...] (compressed in _output_maps)
        n_maps = len(self.M)
        self._M_stack = np.ascontiguousarray(
            np.concatenate(list(self.M), axis=1) if n_maps else np.zeros((0, 0)))
        self._vel_coef = np.ascontiguousarray(self.vel_coef, dtype=float) if n_maps else \
            np.zeros((0, self.disp_coef.shape[0], len(self.times)))
        self._v0w = np.ascontiguousarray(np.outer(self.v0, b.w)) if self.n_velocity else \
            np.zeros((0, len(self.times)))
        self._disp_coef = np.ascontiguousarray(self.disp_coef, dtype=float)
        self.kernels = KERNELS[backend](self.coef, self.A_base, self.A_terms, self.f, self.P,
                                        self._disp_coef, self._vel_coef, self._v0w)
        self._full_order: FullOrderOperator | None = None
        self._projection: ReducedProjection | None = None
        self._maps: tuple[OutputMaps, OutputMaps] | None = None

    # --- construction --------------------------------------------------------------
    @classmethod
    def build(cls, scene: Scene, parameters: Sequence[str] = DEFAULT_PARAMETERS,
              box: Mapping[str, tuple[float, float]] | None = None, tol: float = 1e-6,
              cache: bool = True, progress: Callable[[str], None] | None = None,
              **options) -> ReducedOperator:
        """Build the reduced operator of ``scene`` (or load it from the cache).

        Parameters
        ----------
        scene : Scene
        parameters : sequence of str
            Free parameters, a subset of :data:`~bayesart.scene.parameters.PARAMETERS`
            (by default G_s and alpha). The spot's free parameters (alpha, z0, phi0, r0)
            get an empirical interpolation of its field over their box; G_0 free makes
            the wall's stiffness a term of its own.
        box : mapping, optional
            Bounds of each free parameter (scene units); by default G_s and G_0 in
            [3e6, 1.5e7] Pa, alpha in [0.2, 10]. The centre's (z0, phi0, r0) have no
            default: they depend on the geometry.
        tol : float
            Target of the greedy: bound on the relative energy error of the
            displacement over the training grid.
        cache : bool
            Load from and save to the cache (``$BAYESART_CACHE/reduced``).
        progress : callable, optional
            Receives one line of text per greedy step.
        **options
            ``max_size``, ``n_train``, ``snapshot_solver`` of
            :func:`~bayesart.reduced.offline.build_offline`.
        """
        parameters = tuple(parameters)
        unknown = [p for p in parameters if p not in REDUCED_PARAMETERS]
        if unknown or not parameters or len(set(parameters)) != len(parameters):
            raise ValueError(f"`parameters` must be distinct names from {REDUCED_PARAMETERS}, "
                             f"but got {parameters}")
        box = check_box(parameters, DEFAULT_BOX if box is None else box)
        if not 0 < tol < 1:
            raise ValueError(f"`tol` must be in (0, 1), but got {tol}")
        bad = sorted(set(options) - set(BUILD_DEFAULTS))
        if bad:
            raise ValueError(f"unknown option {bad[0]!r}; allowed: 'max_size', 'n_train', "
                             "'snapshot_solver'")
        # an option at its default is the same build: it leaves the cache key alone
        options = {k: v for k, v in options.items() if v != BUILD_DEFAULTS[k]}
        if not cache:
            return cls._build(scene, parameters, box, tol, progress, options, None, None)
        basis_path, outputs_path = cache_paths(scene, parameters, box, tol, options)
        rom = cls._load(scene, parameters, basis_path, outputs_path)
        if rom is not None:
            return rom
        with build_lock(basis_path):  # one process builds, the others wait and load
            rom = cls._load(scene, parameters, basis_path, outputs_path)
            if rom is not None:
                return rom
            basis = load_parts(basis_path)
            if basis is None:  # a cached basis over a larger box (and as fine) serves too
                larger = covering_basis(scene, parameters, box, tol, options)
                if larger is not None:
                    rom = cls._load(scene, parameters, larger, outputs_path_of(larger, scene))
                    if rom is not None:
                        return rom
                    basis = load_parts(larger)
                    basis_path, outputs_path = larger, outputs_path_of(larger, scene)
            if basis is None:
                identity = {"family": np.array(family_key(scene, parameters, options)),
                            "box": np.array([box[k] for k in parameters], dtype=float),
                            "tol": np.array(float(tol))}
                return cls._build(scene, parameters, box, tol, progress, options, basis_path,
                                  outputs_path, identity)
            arrays, report = basis
            return cls._new_points(scene, parameters, arrays,
                                   dict(report, cache_file=str(basis_path)), outputs_path)

    @classmethod
    def _load(cls, scene: Scene, parameters: tuple, basis_path: Path, outputs_path: Path
              ) -> ReducedOperator | None:
        start = time.perf_counter()
        basis = load_parts(basis_path)
        outputs = load_parts(outputs_path) if basis is not None else None
        if outputs is None:
            return None
        report = dict(basis[1], output_maps_s=outputs[1].get("output_maps_s", math.nan),
                      cached_load_s=time.perf_counter() - start, cache_file=str(basis_path),
                      outputs_file=str(outputs_path))
        return cls(scene, parameters, {**basis[0], **outputs[0]}, report)

    @classmethod
    def _build(cls, scene: Scene, parameters: tuple, box, tol: float, progress, options,
               basis_path: Path | None, outputs_path: Path | None,
               identity: dict | None = None) -> ReducedOperator:
        op = FullOrderOperator(scene, parameters)
        result = build_offline(op, box, tol, progress=progress, **options)
        basis = ReducedBasis.from_arrays(result.arrays)
        if outputs_path is not None:
            save_parts(basis_path, outputs_path, basis.to_arrays(), result.report, identity)
        report = dict(result.report, cache_file=str(basis_path) if basis_path else None)
        rom = cls(scene, parameters, basis, report)
        rom._full_order = op
        return rom

    @classmethod
    def _new_points(cls, scene: Scene, parameters: tuple, arrays: dict, report: dict,
                    outputs_path: Path) -> ReducedOperator:
        """The cached basis read at ``scene``'s points and times (no greedy)."""
        op, arrays, report = outputs_at_new_points(scene, parameters, arrays, report,
                                                   outputs_path)
        rom = cls(scene, parameters, ReducedBasis.from_arrays(arrays), report)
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
        if self._full_order is None:
            self._full_order = FullOrderOperator(self.scene, self.parameters)
        return self._full_order

    def release_full_order(self) -> None:
        """Drop the full-order operator a fresh build keeps; :attr:`full_order` sets it up again."""
        self._full_order = None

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
        lead = int(self.coef.wall_term)  # the wall's G_0 term is not an EIM term
        if not 1 + lead <= q <= Q or (q != Q and not self._field_free):
            raise ValueError(f"`eim_terms` must be in [{1 + lead}, {Q}] (the spot's field free) "
                             f"or {Q}, but got {q}")
        b, r = self.basis.truncated(size, q - lead, self._field_free), size
        report = dict(self.report, basis_size=r, eim_terms=q - lead if self._field_free else 0)
        return type(self)(self.scene, self.parameters, b, report, self.backend)

    def at_displacement_points(self, points: np.ndarray) -> ReducedOperator:
        """The same reduced operator observing the displacement at other ``points`` (n, 3; m).

        The basis is kept and only the observation rows C_u V are rebuilt (it
        needs the full-order solid, set up on first use). The displacement bound
        is not certified at the new points (its output norm is not recomputed):
        :meth:`error_bound` refuses.
        """
        pts = np.asarray(points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
            raise ValueError(f"`points` must be finite with shape (n, 3), but got {pts.shape}")
        solid = self.full_order.solid
        C = observation_matrix(solid.spaces.u, pts, what="displacement point")
        basis = self.basis.replace(Cu=np.ascontiguousarray(C.tocsr()[:, solid.free] @ self.basis.V),
                                   displacement_points=pts, sigma_u=math.nan)
        rom = type(self)(self.scene, self.parameters, basis, dict(self.report), self.backend)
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
        b = self.basis
        du = point_indices(displacement, self.n_displacement, "displacement")
        dv = point_indices(velocity, self.n_velocity, "velocity")
        dt = time_indices(times, len(self.times))
        rows_u = (3 * du[:, None] + np.arange(3)).ravel()
        rows_v = (3 * dv[:, None] + np.arange(3)).ravel()
        changes = {"times": b.times[dt], "w": b.w[dt], "dw": b.dw[dt],
                   "disp_coef": b.disp_coef[:, dt], "vel_coef": b.vel_coef[..., dt],
                   "Cu": b.Cu[rows_u], "displacement_points": b.displacement_points[du],
                   "velocity_points": b.velocity_points[dv]}
        if self.n_velocity:
            changes["v0"] = b.v0[rows_v]
            if len(b.M):
                changes["M"] = b.M[:, rows_v]
        rom = type(self)(self.scene, self.parameters, b.replace(**changes), dict(self.report),
                         self.backend)
        rom._full_order = self._full_order
        # the rows of the compressed maps: the same values as this operator's; its truncation
        # (computed in the bound from R and U_k) bounds the rows' truncation
        disp, vel = self.output_maps()
        rom._maps = (OutputMaps(np.ascontiguousarray(disp.left[rows_u]), disp.right, disp.R,
                                disp.U),
                     OutputMaps(np.ascontiguousarray(vel.left[rows_v]) if len(vel.left)
                                else vel.left, vel.right, vel.R, vel.U))
        return rom

    # --- sizes ---------------------------------------------------------------------
    @property
    def size(self) -> int:
        """Reduced basis size r."""
        return len(self.f)

    @property
    def box(self) -> dict[str, tuple[float, float]]:
        """Bounds of each free parameter the operator was built (and certified) for."""
        return {k: (float(lo), float(hi))
                for k, (lo, hi) in zip(self.parameters, self.basis.trained_box, strict=True)}

    @property
    def field_free(self) -> bool:
        """Whether the spot's field moves or changes shape (an EIM of it; else one exact term)."""
        return self._field_free

    @property
    def n_terms(self) -> int:
        """Number of theta-dependent affine terms (the wall's G_0, the EIM terms, or 1)."""
        return len(self.A_terms)

    # --- the parameters ------------------------------------------------------------
    def rows(self, T, checked: bool = False) -> np.ndarray:
        """All six parameters of the rows of free values ``T`` (or of one theta), checked.

        SI units, in the order of :data:`~bayesart.scene.parameters.PARAMETERS`: shape (n, 6).
        ``checked``: ``T`` is an array that :func:`theta_rows` returned (not checked again).
        """
        if checked:
            T = np.asarray(T)
        elif isinstance(T, np.ndarray) and T.shape == (len(self.parameters),):
            T = theta_rows(T[None], self.parameters)  # one theta as an array: the fast check
        elif isinstance(T, Mapping) or np.ndim(T) == 1:
            p = parse_theta(T, self.parameters, self._fixed)
            T = np.array([[p[k] for k in self.parameters]])
        else:
            T = theta_rows(T, self.parameters)
        P = np.empty((len(T), len(self._row)))
        P[:] = self._row
        P[:, self._cols] = T * self._si[self._cols]
        return P

    def coefficients(self, theta: Theta) -> tuple[np.ndarray, np.ndarray]:
        """The affine coefficients of the reduced system at ``theta``, and its six parameters (SI)."""
        p = self.rows(theta)
        return self.kernels.coefficients_batch(p)[0], p[0]

    def coefficients_batch(self, T: np.ndarray) -> np.ndarray:
        """Affine coefficients for the rows of ``T`` (free values), shape (n, n_terms)."""
        return self.kernels.coefficients_batch(self.rows(T))

    # --- online evaluation ---------------------------------------------------------
    def states(self, theta) -> np.ndarray:
        """Reduced states (a, b_1, ...) as columns, shape (r, n_states)."""
        return self.kernels.states(self.coefficients(theta)[0])

    def stacked_states(self, Z: np.ndarray) -> np.ndarray:
        """W = [Z c_0; Z c_1; ...], the input of the stacked velocity map, shape (n_maps r, p)."""
        return np.concatenate([Z @ c for c in self._vel_coef], axis=0)

    def output_maps(self) -> tuple[OutputMaps, OutputMaps]:
        """The displacement and velocity maps compressed to the outputs they reach.

        Built on first use, by :func:`~bayesart.reduced.kernels.compress` of ``Cu`` with
        inputs ``Z d`` and of the stacked velocity map ``M`` with inputs ``W`` over the
        training set: each map becomes ``(Q U_k)(U_k^T R)``, with ``k`` the smallest for
        which the truncation ``||(I - U_k U_k^T) R Y||`` is at most ``kernels.OUTPUT_TOL``
        of ``||M Y|| = ||R Y||`` at every training point (for the velocity, of the
        wall-driven part; the base flow ``v0`` is exact). :meth:`error_bound` adds that
        truncation exactly, and :meth:`jacobian` differentiates the same compressed maps.

        Returns
        -------
        displacement, velocity : OutputMaps
        """
        if self._maps is None:
            Zs = [self.states(t) for t in self.basis.training_theta]
            p = len(self.times)
            disp = compress(self.Cu, [Z @ self._disp_coef for Z in Zs], p)
            if self.n_velocity and self._M_stack.size:
                vel = compress(self._M_stack, [self.stacked_states(Z) for Z in Zs], p)
            else:
                n_in = self._M_stack.shape[1] if self._M_stack.size else 0
                vel = OutputMaps(np.zeros((3 * self.n_velocity, 0)), np.zeros((0, n_in)),
                                 np.zeros((0, 0)), np.zeros((0, 0)))
            self._maps = (disp, vel)
        return self._maps

    def outputs(self, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Displacement (3 n_u, p) and velocity (3 n_v, p) of the reduced states ``Z``."""
        return self.kernels.outputs(Z, *self.output_maps())

    def _rows_inside(self, theta, extrapolate: bool) -> np.ndarray:
        """:meth:`rows` of ``theta``, refused outside the box unless ``extrapolate``."""
        P = self.rows(theta)
        if not extrapolate:
            check_inside(P[:, self._cols] / self._si[self._cols], self.parameters, self.box,
                         "this reduced operator")
        return P

    def predict(self, theta, *, extrapolate: bool = False) -> Measurements:
        """Predicted displacement and velocity at the measurement points (SI).

        Outside the box the operator was trained on its prediction is an extrapolation
        that its error bound does not cover: refused (a ``ValueError`` naming the
        parameter, its value and the box) unless ``extrapolate`` is True.
        """
        P = self._rows_inside(theta, extrapolate)
        # numba: one compiled call for all of it
        disp, vel = self.kernels.predict(P[0], *self.output_maps())
        p = len(self.times)
        return Measurements(times=self.times, displacement=disp.reshape(-1, 3, p),
                            velocity=vel.reshape(-1, 3, p),
                            displacement_points=self.displacement_points,
                            velocity_points=self.velocity_points)

    def jacobian(self, theta, *, extrapolate: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Derivatives of the predictions in the free parameters.

        Outside the box: refused as by :meth:`predict`.

        Returns
        -------
        displacement : ndarray, shape (n_u, 3, p, k)
        velocity : ndarray, shape (n_v, 3, p, k)
            Per unit of each free parameter (Pa; per length_unit^2), in the
            order of ``parameters``.
        """
        P = self._rows_inside(theta, extrapolate)
        c, p = self.kernels.coefficients_batch(P)[0], P[0]
        dc = self.coef.derivatives(p, self.parameters) * self._si[self._cols, None]
        A = self.A_base + np.tensordot(c, self.A_terms, 1)
        L = np.linalg.cholesky(A)
        Z = cho(L, np.column_stack([self.f] + [Pi @ cho(L, self.f) for Pi in self.P]))
        a, b = Z[:, 0], Z[:, 1:]
        p = len(self.times)
        disp, vel = self.output_maps()
        out_u, out_v = [], []
        for dc_k in dc:
            dA = np.tensordot(dc_k, self.A_terms, 1)
            da = -cho(L, dA @ a)
            dZ = [da] + [cho(L, self.P[i] @ da - dA @ b[:, i]) for i in range(b.shape[1])]
            du = disp.left @ (disp.right @ (np.column_stack(dZ) @ self.disp_coef))
            dv = np.zeros((3 * self.n_velocity, p))
            if len(vel.right):  # the compressed velocity map of `predict`
                dv = vel.left @ (vel.right @ self.stacked_states(np.column_stack(dZ)))
            out_u.append(du.reshape(-1, 3, p))
            out_v.append(dv.reshape(-1, 3, p))
        return np.stack(out_u, axis=-1), np.stack(out_v, axis=-1)

    # --- certification ------------------------------------------------------------
    def error_bound(self, theta: Theta) -> ErrorBound:
        """A-posteriori bound and estimates of the reduced prediction (see :class:`ErrorBound`)."""
        return error_bound(self, theta)

    # --- the misfit ---------------------------------------------------------------
    def project(self, data: Observation | Measurements, error=None) -> ReducedProjection:
        """The Gaussian misfit of ``data`` (and its error rows) as forms in the reduced states.

        The projection of the last dataset is kept: repeated calls cost nothing.
        """
        p = self._projection
        if p is None or p.source is not data or p.error is not error:
            self._projection = ReducedProjection(self, data, error)
        return self._projection
