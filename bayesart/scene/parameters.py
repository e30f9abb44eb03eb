r"""The parameters of the wall's stiffness that a plan may free, and their one rule.

The wall's shear modulus is (docs/model.md §1)

    G(x) = (G_s - G_0) exp(-alpha |x - x0|^2) + G_0,
    x0 = (r0 cos phi0, r0 sin phi0, z0),

so the stiff spot is named by six numbers:

========  ==========================  ========================================
name      unit                        meaning
========  ==========================  ========================================
G_s       Pa                          the modulus at the spot's centre
alpha     per length_unit^2           the spot's concentration (width ~ 1/sqrt)
z0        length_unit                 the centre's axial position
phi0      rad                         the centre's angle around the axis
r0        length_unit                 the centre's distance from the axis
G_0       Pa                          the healthy wall's modulus
========  ==========================  ========================================

A scene fixes all six (``wall.shear_modulus``: G_0, G_s, alpha and the centre in
Cartesian coordinates); a plan frees some of them. Theta always carries the
scene's ``length_unit`` (mm for the default scenes): alpha per mm^2, z0 and r0 in mm.
phi0 is periodic: any finite angle is allowed and means the same as its value
in (-pi, pi].
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

__all__ = ["DEFAULT_PARAMETERS", "PARAMETERS", "PARAMETER_UNITS", "PERIODIC",
           "centre", "check_parameter", "in_domain", "scene_parameters"]

PARAMETERS = ("G_s", "alpha", "z0", "phi0", "r0", "G_0")
"""Every parameter of the stiffness field, in this order wherever all of them are listed."""

DEFAULT_PARAMETERS = ("G_s", "alpha")
"""The free parameters when none are named: the spot's stiffness and width (the thesis's)."""

PARAMETER_UNITS = {"G_s": "Pa", "alpha": "per length_unit^2", "z0": "length_unit",
                   "phi0": "rad", "r0": "length_unit", "G_0": "Pa"}

PERIODIC = frozenset({"phi0"})
"""Parameters on a circle (period 2 pi)."""

_ALLOWED = {"G_s": "(0, inf)", "alpha": "[0, inf)", "z0": "(-inf, inf)",
            "phi0": "(-inf, inf) (an angle, periodic)", "r0": "[0, inf)", "G_0": "(0, inf)"}


def in_domain(name: str, values) -> np.ndarray:
    """Whether each of ``values`` lies in the parameter's domain, elementwise.

    The domain: finite, and a modulus > 0, alpha and r0 >= 0.
    """
    v = np.asarray(values, dtype=float)
    ok = np.isfinite(v)
    if name in ("G_s", "G_0"):
        ok &= v > 0
    elif name in ("alpha", "r0"):
        ok &= v >= 0
    return ok


def check_parameter(name: str, value: float, where: str = "") -> None:
    """Refuse a value outside the parameter's domain, naming both.

    Raises
    ------
    ValueError
        For an unknown name, a value that is not finite, a modulus <= 0, or a
        negative alpha or r0. Whether z0 and r0 lie inside the geometry is the
        scene's to check (:meth:`~bayesart.scene.Scene.stiffness`).
    """
    if name not in _ALLOWED:
        raise ValueError(f"`theta` has {name!r}, which is not a parameter (one of "
                         f"{PARAMETERS})")
    if not bool(in_domain(name, float(value))):
        raise ValueError(f"`theta[{name!r}]` must be finite and in {_ALLOWED[name]}, "
                         f"but {where}got {value}")


def centre(r0, phi0, z0) -> np.ndarray:
    """The spot's centre (x, y, z) from its cylindrical coordinates; shape (..., 3)."""
    r0, phi0, z0 = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (r0, phi0, z0)))
    return np.stack([r0 * np.cos(phi0), r0 * np.sin(phi0), z0], axis=-1)


def scene_parameters(values: Mapping[str, Mapping]) -> dict[str, float]:
    """All six parameters as a scene's ``values`` fix them (scene units)."""
    g = values["wall.shear_modulus"]
    x, y, z = (float(c) for c in g["center"])
    return {"G_s": float(g["G_s"]), "alpha": float(g["alpha"]), "z0": z,
            "phi0": math.atan2(y, x), "r0": math.hypot(x, y), "G_0": float(g["G_0"])}

