r"""A reference with the physics the model leaves out: the wall at finite strain.

The forward model's solid is linear (small strain). :class:`FiniteStrainModel` is
the scene's full-order model with the wall's nonlinearity added: at each time t_j
the neo-Hookean solid (:func:`~bayesart.verification.finite_strain.solve_finite_strain`,
the same mixed elements and the same G(x)) under the lumen pressure
p_j = (p_amplitude - drop / 2) w(t_j) gives u_NH(p_j), and the model's displacement
gains

    c_j = u_NH(p_j) - p_j u_1,

u_1 the small-strain solution per pascal under the same (dead) load. The load acts on
the reference surface in both, so c_j is the solid's own nonlinearity (material and
geometric, O(p^2)); the pressure's following of the moved wall is already in the
model to first order, and its product with c_j is third order. The lumen moves with
c_j: the velocity gains the flow perturbation of the wall displacement c_j and its
rate 2 (dw/dt / w) c_j (c grows as p^2), as the model's own second-order rest does.

On the default scene the strain is small throughout the prior box (0.4 % at
G_s = 3 MPa, alpha = 0.2 mm^-2, at 16 kPa) and c is about 0.5 % of the displacement,
nearly whatever theta: a systematic error that matters when the noise is smaller.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from ..measure.measurements import Measurements
from ..operators import FullOrderOperator
from ..operators.protocol import PARAMETERS
from ..scene import Scene
from ..verification.finite_strain import FiniteStrainResult, solve_finite_strain

__all__ = ["FiniteStrainModel"]


class FiniteStrainModel:
    """The scene's full-order prediction with the wall's finite-strain nonlinearity.

    Parameters
    ----------
    scene : Scene
        Its own mesh (the model's discretization: only the physics differs).
    parameters : sequence of str
        The free parameters of :meth:`predict`'s ``theta`` (all by default).
    tol : float
        Newton's tolerance on the relative update.

    Attributes
    ----------
    operator : FullOrderOperator
        The small-strain model the nonlinearity is added to.
    last : dict
        Of the last :meth:`predict`: ``max_strain``, ``relative_correction`` (|C c| / |C u|
        at the displacement points, largest over the times), ``newton_iterations`` and
        ``seconds``.
    """

    def __init__(self, scene: Scene, parameters: Sequence[str] = PARAMETERS,
                 tol: float = 1e-10):
        self.operator = FullOrderOperator(scene, parameters)
        self.parameters = self.operator.parameters
        self.tol = tol
        ld = scene.config.load
        w, _ = self.operator.waveform
        self.pressures = (ld.pressure_amplitude - ld.axial_pressure_drop / 2) * w
        self.last: dict = {}

    def corrections(self, theta) -> tuple[np.ndarray, list[FiniteStrainResult]]:
        """c_j (solid dofs, one column per time) and the finite-strain solutions, in load order."""
        solid = self.operator.solid
        G = self.operator.shear_modulus(theta)
        unit, _ = solid.solve(G, 1.0)
        levels, which = np.unique(self.pressures, return_inverse=True)  # equal ones share
        results: list[FiniteStrainResult] = []
        for p in levels:
            results.append(solve_finite_strain(solid, G, float(p), tol=self.tol,
                                               follower=False,
                                               start=results[-1] if results else None))
        c = np.column_stack([results[i].displacement - p * unit
                             for i, p in zip(which, self.pressures, strict=True)])
        return c, results

    def predict(self, theta) -> Measurements:
        """The full-order prediction at ``theta`` plus the finite-strain corrections."""
        start = time.perf_counter()
        op = self.operator
        pred = op.predict(theta)
        c, results = self.corrections(theta)
        disp = np.array(pred.displacement, dtype=float)
        vel = np.array(pred.velocity, dtype=float)
        w, dw = op.waveform
        shift = np.zeros_like(disp)
        for j in range(len(op.times)):
            shift[:, :, j] = (op.C_u @ c[:, j]).reshape(-1, 3)
            if op.flow is not None:
                v = op.perturbation(j, c[:, j], 2 * dw[j] / w[j] * c[:, j])
                vel[:, :, j] += (op.C_v @ v).reshape(-1, 3)
        disp += shift
        self.last = {"max_strain": max(r.max_strain for r in results),
                     "relative_correction": float(max(
                         np.linalg.norm(shift[..., j]) / np.linalg.norm(pred.displacement[..., j])
                         for j in range(len(op.times)))),
                     "newton_iterations": [sum(r.newton_iterations) for r in results],
                     "seconds": time.perf_counter() - start}
        return Measurements(times=pred.times, displacement=disp, velocity=vel,
                            displacement_points=pred.displacement_points,
                            velocity_points=pred.velocity_points)
