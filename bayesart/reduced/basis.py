"""The offline arrays of a reduced operator, each with its name, shape and meaning.

r is the basis size, Q the number of affine (EIM) terms, n_s the number of reduced
states (the unit-load state a and its corrections b_i), p the number of time
instants, n_u and n_v the displacement and velocity points, n_m the velocity maps.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

__all__ = ["ReducedBasis"]


@dataclass(frozen=True)
class ReducedBasis:
    """What the offline stage computed; saved as one ``.npz``, loaded without pickling.

    Attributes
    ----------
    A_base, A_terms : ndarray, (r, r) and (Q, r, r)
        The reduced system A_r = A_base + sum_m c_m A_terms[m] (SPD); the coefficients c
        of :mod:`bayesart.reduced.coefficients` (the wall's G_0 first when it is free).
    f : ndarray, (r,)
        The reduced unit load.
    P : ndarray, (n_s - 1, r, r)
        The correction operators: b_i solves A_r b_i = P_i a.
    V : ndarray, (n_free, r)
        The basis (free displacement dofs of the full-order solid).
    Cu : ndarray, (3 n_u, r)
        The displacement observation rows C_u V.
    M : ndarray, (n_m, 3 n_v, r)
        The velocity maps of the states (empty without velocity points).
    v0 : ndarray, (3 n_v,)
        The base flow at the velocity points, at unit load.
    disp_coef, vel_coef : ndarray, (n_s, p) and (n_m, n_s, p)
        Time coefficients of the states in the displacement and in each velocity map.
    maps : tuple of str
        The velocity maps' kinds; ``kind`` the flow perturbation.
    eim_B, eim_x : ndarray, (M, M) and (M, 3)
        The EIM's lower-triangular matrix and its magic points (m); M = 0 points for a
        fixed field.
    eim_error : float
        Largest EIM error of the field over a check set of the trained box of the
        spot's free parameters (nan: not certified).
    gram : ndarray
        Gram matrix of the residual's affine pieces, ordered [f | K_0 V | ... | P_0 V | ...].
    sigma_u : float
        Norm estimate of the displacement map (nan: not certified at these points).
    sigma_v, gamma : ndarray, (n_m,) and (n_s - 1,)
        Norm estimates of the velocity maps and of the correction operators.
    G_0 : float
        The reference wall modulus G_ref of the energy inner product (the scene's G_0), Pa.
    w, dw : ndarray, (p,)
        The load's time factor and its rate at the times.
    times : ndarray, (p,)
    displacement_points, velocity_points : ndarray, (n_u, 3) and (n_v, 3)
        m.
    training_theta, chosen_theta : ndarray, (n_train, k) and (n_greedy, k)
        The greedy's training grid and the parameters it chose.
    trained_box : ndarray, (k, 2)
        The bounds of each free parameter the build was asked for (the training grid
        lies inside them: a Sobol set for more than two parameters stops short of them).
    greedy_history : ndarray, (n_greedy,)
        The largest training bound after each greedy step.
    flow_fields : ndarray, (n_m, N_flow, r)
        The flow fields (velocity dofs) of the velocity maps for each basis vector: the
        maps at any points are read from them (:func:`~bayesart.reduced.structure.output_arrays`).
    mesh_motion : ndarray, (N_flow, r)
        The mesh motion of the mesh-derivative map (empty without it).
    base_unit : ndarray, (N_flow,)
        The base flow at unit load (empty without velocity).

    Notes
    -----
    The arrays of :data:`~bayesart.reduced.structure.OUTPUT_FIELDS` depend on the
    measurement points and times; all others do not, and are cached apart from them.
    """

    A_base: np.ndarray
    A_terms: np.ndarray
    f: np.ndarray
    P: np.ndarray
    V: np.ndarray
    Cu: np.ndarray
    M: np.ndarray
    v0: np.ndarray
    disp_coef: np.ndarray
    vel_coef: np.ndarray
    maps: tuple[str, ...]
    kind: str
    eim_B: np.ndarray
    eim_x: np.ndarray
    eim_error: float
    gram: np.ndarray
    sigma_u: float
    sigma_v: np.ndarray
    gamma: np.ndarray
    G_0: float
    w: np.ndarray
    dw: np.ndarray
    times: np.ndarray
    displacement_points: np.ndarray
    velocity_points: np.ndarray
    training_theta: np.ndarray
    trained_box: np.ndarray
    chosen_theta: np.ndarray
    greedy_history: np.ndarray
    flow_fields: np.ndarray
    mesh_motion: np.ndarray
    base_unit: np.ndarray

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> ReducedBasis:
        """From the arrays of an ``.npz`` (or the offline stage); names each missing one."""
        names = [f.name for f in dataclasses.fields(cls)]
        a = dict(arrays)
        r = np.shape(a["A_base"])[0]
        if "M" not in a:  # no velocity points: no maps and no map norms
            a["M"] = np.zeros((0, 0, r))
            a.setdefault("sigma_v", np.zeros(0))
        if np.size(a.get("maps", ())) == 0:  # no velocity maps: no flow fields
            a.setdefault("flow_fields", np.zeros((0, 0, r)))
            a.setdefault("mesh_motion", np.zeros((0, r)))
            a.setdefault("base_unit", np.zeros(0))
        if "trained_box" not in a and "training_theta" in a:  # saved before it was kept
            T = np.asarray(a["training_theta"])
            a["trained_box"] = np.column_stack([T.min(axis=0), T.max(axis=0)])
        missing = [n for n in names if n not in a]
        if missing:
            raise ValueError(f"the reduced operator's arrays lack {missing}")
        values = {n: np.asarray(a[n]) for n in names}
        for n in ("eim_error", "sigma_u", "G_0"):
            values[n] = float(values[n])
        values["maps"] = tuple(str(m) for m in np.atleast_1d(values["maps"]))
        values["kind"] = str(values["kind"])
        return cls(**values)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The arrays to save (strings as unicode arrays, so no pickling is needed)."""
        out = {f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)}
        out["maps"] = np.array(self.maps, dtype="U16")
        out["kind"] = np.array(self.kind)
        return out

    @property
    def size(self) -> int:
        """The basis size r."""
        return len(self.f)

    def replace(self, **changes) -> ReducedBasis:
        """A copy with some arrays replaced (the views of a reduced operator)."""
        return dataclasses.replace(self, **changes)

    def truncated(self, size: int, eim_terms: int, field_free: bool) -> ReducedBasis:
        """The basis of its first ``size`` vectors and ``eim_terms`` EIM terms.

        Both are hierarchical, so this is the basis an earlier greedy step (and a shorter
        EIM) gave. Fewer EIM terms than built leave the EIM's error unknown (nan).
        """
        R, r = self.size, size
        Q = len(self.A_terms)  # the affine terms: the EIM's, and the wall's G_0 if free
        lead = Q - len(self.eim_x) if field_free else 0
        q = eim_terms + lead if field_free else Q
        # Gram matrix ordered [f | K_0 V | K_1 V ... | P_0 V | ...]: keep the kept pieces
        keep = [0]
        for k in range(1 + q):
            keep += list(range(1 + k * R, 1 + k * R + r))
        start = 1 + (1 + Q) * R
        for i in range(len(self.P)):
            keep += list(range(start + i * R, start + i * R + r))
        changes = {"A_base": self.A_base[:r, :r], "A_terms": self.A_terms[:q, :r, :r],
                   "f": self.f[:r], "P": self.P[:, :r, :r], "Cu": self.Cu[:, :r],
                   "M": self.M[:, :, :r], "V": self.V[:, :r],
                   "gram": self.gram[np.ix_(keep, keep)],
                   "flow_fields": self.flow_fields[:, :, :r],
                   "mesh_motion": self.mesh_motion[:, :r]}
        if field_free:
            changes.update(eim_B=self.eim_B[:eim_terms, :eim_terms],
                           eim_x=self.eim_x[:eim_terms])
        if q != Q:
            changes["eim_error"] = math.nan
        return self.replace(**changes)
