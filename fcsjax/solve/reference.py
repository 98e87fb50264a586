"""The same closed loop driven by scipy's ``solve_ivp``: an independent integrator, for validation and
as the benchmark's peer (what a user would write without fcsjax's solver).

Per sample: the lanes' step (:func:`fcsjax.physics.fcc.lane_step`, jitted) gives the held currents, then
``solve_ivp`` integrates the jitted vector field of the same plant (with its exact jitted Jacobian
for the implicit methods) over the period. Only the integrator differs from
:func:`fcsjax.solve.closed_loop.simulate_closed_loop`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from scipy.integrate import solve_ivp

from fcsjax.physics import fcc
from fcsjax.physics.params import as_arrays
from fcsjax.solve.closed_loop import ClosedLoop, ClosedLoopInputs, samples
from fcsjax.solve.simulate import scaled_field


def scipy_closed_loop(params, inputs: ClosedLoopInputs, duration: float, *, method: str = "LSODA",
                      rtol: float = 1e-5, atol: float = 1e-5, loop: ClosedLoop | None = None, compiled=None):
    """Simulate like :func:`~fcsjax.solve.closed_loop.simulate_closed_loop`; returns ``(ts, position, n_rhs,
    compiled)`` with ``position`` the surface angle ``theta_s`` (rad), or on the rig's loop
    (:func:`~fcsjax.solve.closed_loop.rig_loop`) the ram position ``xp_1`` (m).

    ``compiled`` (returned by a first call) reuses the jitted functions for another run of the same
    structure, so that a timing excludes compilation.
    """
    loop = ClosedLoop() if loop is None else loop
    params, inputs = as_arrays(params), as_arrays(inputs)
    T = loop.period
    n = samples(loop, duration)
    held = loop.held
    y0, lane0, ok = loop.trim(params, inputs, 0.0)
    if not bool(ok):
        raise RuntimeError("closed-loop trim did not converge")
    scale = held.scales(params)
    z0, unravel = ravel_pytree(jax.tree.map(jnp.divide, y0, scale))
    lanes = loop.lanes(params)
    if compiled is None:
        field = scaled_field(held)

        def rhs(t, z, u):
            return ravel_pytree(field(t, unravel(z), (params, loop.held_inputs(inputs, u), scale)))[0]

        def lane(c, t, z):
            y = jax.tree.map(jnp.multiply, unravel(z), scale)
            return jax.vmap(fcc.lane_step, (0, 0, None, 0, 0, None))(lanes, c, inputs.theta_cmd(t), y.lvdt,
                                                                   jnp.zeros(loop.n_lanes), T)

        def theta(z):
            y = jax.tree.map(jnp.multiply, unravel(z), scale)
            return y.plant.actuator.x_p if loop.n_lanes == 1 else y.plant.surface.theta

        compiled = (jax.jit(rhs), jax.jit(jax.jacfwd(rhs, 1)), jax.jit(lane), jax.jit(theta))
    f, jac, lane_fn, theta_fn = compiled
    z = np.asarray(z0)
    c = lane0
    out = np.empty(n)
    n_rhs = 0
    for k in range(n):
        t = k * T
        out[k] = float(theta_fn(z))
        c, sig = lane_fn(c, t, z)
        u = sig.current
        kw = {} if method in ("RK45", "RK23", "DOP853") else dict(jac=lambda t, z: np.asarray(jac(t, z, u)))
        sol = solve_ivp(lambda t, z: np.asarray(f(t, z, u)), (t, t + T), z, method=method, rtol=rtol, atol=atol,
                        **kw)
        if not sol.success:
            raise RuntimeError(f"solve_ivp ({method}) failed at t = {t:g} s: {sol.message}")
        z = sol.y[:, -1]
        n_rhs += sol.nfev
    return np.arange(n) * T, out, n_rhs, compiled
