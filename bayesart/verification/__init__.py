"""Verification: models and closed forms that check the pipeline, not part of it.

- :mod:`~bayesart.verification.lame`: the layered Lamé tube, a closed-form displacement;
- :mod:`~bayesart.verification.linear`: a linear forward operator with closed-form
  estimators and bounds;
- :mod:`~bayesart.verification.partitioned`: the partitioned (fixed-point) FSI that the
  linearized coupling is checked against;
- :mod:`~bayesart.verification.finite_strain`: the neo-Hookean finite-strain solid that
  the small-strain model is checked against.
"""
