"""Fluid properties: effective bulk modulus, constant or with entrained air."""

from __future__ import annotations

from fcsjax.physics.params import Fluid
from fcsjax.physics.smooth import smooth_relu

# Pa absolute: the pressure below which a liquid column parts (vapour and released air). Mineral
# hydraulic oil's vapour pressure is well below it; the air-release pressure of aerated oil above it.
ABSOLUTE_FLOOR = 1e3


def vapour_pressure(fluid: Fluid):
    """Gauge pressure (Pa) at which the oil cavitates: :data:`ABSOLUTE_FLOOR` absolute."""
    return ABSOLUTE_FLOOR - fluid.atmospheric_pressure


def bulk_modulus(fluid: Fluid, p):
    """Effective bulk modulus (Pa) at gauge pressure ``p`` (Pa), isothermal entrained-air model.

    Per unit volume of liquid there is a volume ``a0`` of free air at atmospheric pressure ``pa``;
    at absolute pressure ``P`` it occupies ``a0 pa / P`` (Boyle). The mixture's modulus is
    ``(1 + a0 pa / P) / (1 / beta_f + a0 pa / P^2)`` (e.g. Merritt sec. 2.5; Jelali & Kroll 2003,
    eq. 3.6 with n = 1). With ``air_fraction = 0`` it is exactly the constant ``bulk_modulus``.
    The absolute pressure is floored smoothly at 1 kPa: below it the mixture is all air anyway.
    """
    pa = fluid.atmospheric_pressure
    p_abs = ABSOLUTE_FLOOR + smooth_relu(p + pa - ABSOLUTE_FLOOR, 1e3)
    x = fluid.air_fraction * pa / p_abs
    return (1.0 + x) / (1.0 / fluid.bulk_modulus + x / p_abs)
