"""Mode select valve piloted by a solenoid operated valve: active, damped, or bypass."""

from __future__ import annotations

from fcsjax.physics.params import ModeValve
from fcsjax.physics.smooth import smoothstep


def target(mv: ModeValve, solenoid, p_supply, p_return):
    """Spool target (1 = active, 0 = damped/bypass).

    The solenoid operated valve (``solenoid`` 0..1, 1 = energised) ports supply pressure to the mode
    valve's pilot, else return pressure; the mode valve goes active once the pilot pressure above
    return passes its spring. Losing the electrical command or the hydraulic pressure both fail it.
    """
    pilot = solenoid * (p_supply - p_return)
    return smoothstep((pilot - mv.switch_low) / (mv.switch_high - mv.switch_low))


def rate(mv: ModeValve, m, m_target):
    """dm/dt: first-order stroke of the mode valve spool."""
    return (m_target - m) / mv.time_constant


def areas(mv: ModeValve, m):
    """(port area to the EHSV, interconnection area A<->B) at spool position ``m`` (m^2)."""
    interconnect = mv.damping_area + mv.bypass * (mv.bypass_area - mv.damping_area)
    return m * mv.open_area, (1.0 - m) * interconnect
