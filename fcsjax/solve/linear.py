"""Exact linearisation of the sampled-data loop about a trim point, and its frequency responses.

The continuous plant (with the LVDT demodulators) is linearised by ``jax.jacfwd`` of its vector field
at the closed-loop trim, on the solver's O(1)-scaled state ``z``: ``dz/dt = A z + B u``. Over one
sample period the lanes' currents are held, so the plant's exact sampled form is the zero-order-hold
discretisation ``z+ = Phi z + Gamma u`` with ``[[Phi, Gamma], [0, I]] = expm([[A, B], [0, 0]] T)``.
The lanes' discrete maps (:func:`fcsjax.physics.fcc.lane_step`) are linearised by ``jacfwd`` as they are (the
quantisers pass the gradient through, the rate limiter and the stop limit are inside their linear
range at a trim point). Composing the two gives the loop's exact small-signal discrete system at the
sample instants, whose frequency responses are evaluated at ``z = exp(j w T)``.

``Linearisation.frequency_response(f, ...)`` offers: the closed loop from the surface command to any
plant output, the loop broken at the servovalve current command (both lanes at once: the symmetric
mode of the two loops), and the continuous plant from one lane's current to any plant output (the
EHSV's own response).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from fcsjax.files.cache import jit
from fcsjax.physics import fcc
from fcsjax.physics.params import as_arrays
from fcsjax.solve.closed_loop import ClosedLoop, ClosedLoopInputs, held_inputs
from fcsjax.solve.simulate import scaled_field


@dataclasses.dataclass(frozen=True)
class Linearisation:
    """The loop's small-signal model at a trim point (numpy arrays; deviations from the trim).

    Discrete closed loop, state ``x = (z, c)`` (plant scaled state, both lanes' states), input the
    surface command ``r`` (rad): ``x+ = Acl x + Bcl r``. Loop broken at the currents: input the plant's
    currents ``v`` (A, both lanes), output the lanes' currents ``w``: ``x+ = Aol x + Bol v``,
    ``w = Col x``. Plant outputs ``y = Cy z``, named in ``output_names``.
    """

    period: float
    A: np.ndarray  # continuous plant, scaled state
    B: np.ndarray  # (n, 2), per ampere of each lane's current
    Acl: np.ndarray
    Bcl: np.ndarray
    Aol: np.ndarray
    Bol: np.ndarray
    Col: np.ndarray
    Cy: np.ndarray  # (n_outputs, n)
    output_names: tuple
    pilot_block: np.ndarray  # A's (x_v, v_v, p_pilot) block of lane 1 (flapper held)

    def _out(self, name: str) -> np.ndarray:
        if name not in self.output_names:
            raise KeyError(f"no plant output {name!r} (has: {', '.join(self.output_names)})")
        return self.Cy[self.output_names.index(name)]

    def closed_loop(self, f, output: str = "theta_s") -> np.ndarray:
        """Closed-loop response from the command to plant ``output`` at the samples (SI per rad)."""
        n = self.Acl.shape[0]
        c = np.concatenate([self._out(output), np.zeros(n - self.Cy.shape[1])])
        return _discrete_response(self.Acl, self.Bcl[:, None], c[None, :], f, self.period)[:, 0, 0]

    def loop(self, f, lane: int | None = None) -> np.ndarray:
        """Open loop ``L`` broken at the current command (negative feedback convention).

        ``lane=None``: both lanes broken together (the symmetric mode of the pair); ``lane=k``: lane k
        broken, the other lane's loop closed (what lane k alone sees, the other actuator holding).
        """
        if lane is None:
            h = _discrete_response(self.Aol, self.Bol, self.Col, f, self.period)  # (nf, 2 out, 2 in)
            return -0.5 * h.sum(axis=(1, 2))
        other = 1 - lane
        a = self.Aol + self.Bol[:, [other]] @ self.Col[[other], :]
        h = _discrete_response(a, self.Bol[:, [lane]], self.Col[[lane], :], f, self.period)
        return -h[:, 0, 0]

    def plant(self, f, output: str, lane: int = 0) -> np.ndarray:
        """Continuous plant response from lane ``lane``'s current (A) to ``output`` (SI)."""
        s = 2j * np.pi * np.asarray(f, dtype=float)
        n = self.A.shape[0]
        c = self._out(output)
        return np.array([c @ np.linalg.solve(si * np.eye(n) - self.A, self.B[:, lane]) for si in s])

    def pilot_natural_frequency_hz(self) -> float:
        """|lambda| / 2 pi of the oscillatory pair of the pilot stage (lane 1), flapper held."""
        ev = np.linalg.eigvals(self.pilot_block)
        pair = ev[np.abs(ev.imag) > 0]
        return float(np.abs(pair[0]) / (2 * np.pi)) if pair.size else float("nan")


def _discrete_response(a, b, c, f, period):
    zs = np.exp(2j * np.pi * np.asarray(f, dtype=float) * period)
    n = a.shape[0]
    return np.stack([c @ np.linalg.solve(z * np.eye(n) - a, b) for z in zs])


def zoh(a, b, period):
    """Zero-order-hold discretisation: ``(Phi, Gamma)`` of ``dz/dt = A z + B u`` over ``period``."""
    n, m = b.shape
    big = jnp.zeros((n + m, n + m)).at[:n, :n].set(a).at[:n, n:].set(b)
    e = jax.scipy.linalg.expm(big * period)
    return e[:n, :n], e[:n, n:]


@jit
def _matrices(loop: ClosedLoop, params, inputs: ClosedLoopInputs, t0):
    y0, lane0, ok = loop.trim(params, inputs, t0)
    held = loop.held
    scale = held.scales(params)
    z0, unravel = ravel_pytree(jax.tree.map(jnp.divide, y0, scale))
    u0 = lane0.current
    field = scaled_field(held)
    lanes = loop.lanes(params)
    T = loop.period

    def rates(z, u):
        return ravel_pytree(field(t0, unravel(z), (params, held_inputs(inputs, u), scale)))[0]

    A = jax.jacfwd(rates, 0)(z0, u0)
    B = jax.jacfwd(rates, 1)(z0, u0)
    phi, gamma = zoh(A, B, T)

    c0, unravel_c = ravel_pytree(lane0)

    def lanes_map(c, z, r):
        y = jax.tree.map(jnp.multiply, unravel(z), scale)
        lane, sig = jax.vmap(fcc.lane_step, (0, 0, None, 0, 0, None))(lanes, unravel_c(c), r, y.lvdt, jnp.zeros(2), T)
        return ravel_pytree(lane)[0], sig.current

    r0 = inputs.theta_cmd(t0)
    (Fc, Fz, Fr), (Gc, Gz, Gr) = [jax.jacfwd(lambda c, z, r, i=i: lanes_map(c, z, r)[i], (0, 1, 2))(c0, z0, r0)
                                  for i in (0, 1)]
    n, m = z0.shape[0], c0.shape[0]
    # Closed loop: z+ = Phi z + Gamma u, u = Gc c + Gz z + Gr r; c+ = Fc c + Fz z + Fr r.
    Acl = jnp.block([[phi + gamma @ Gz, gamma @ Gc], [Fz, Fc]])
    Bcl = jnp.concatenate([gamma @ Gr, Fr])
    # Broken at the currents: the plant takes v, the lanes' output w is observed (r = 0).
    Aol = jnp.block([[phi, jnp.zeros((n, m))], [Fz, Fc]])
    Bol = jnp.concatenate([gamma, jnp.zeros((m, 2))])
    Col = jnp.concatenate([Gz, Gc], axis=1)

    def outputs(z):
        y = jax.tree.map(jnp.multiply, unravel(z), scale)
        return held.outputs(t0, y, params, held_inputs(inputs, u0))

    Cy = jax.jacfwd(outputs)(z0)

    # Lane 1's pilot-stage block: (x_v, v_v, p_pilot) with everything else held.
    def mark(name):
        tree = jax.tree.map(jnp.zeros_like, y0)
        leaf = getattr(tree.plant.actuators, name).at[0].set(1.0)
        tree = eqx.tree_at(lambda t: getattr(t.plant.actuators, name), tree, leaf)
        return jnp.argmax(ravel_pytree(tree)[0])

    idx = jnp.stack([mark(k) for k in ("x_v", "v_v", "p_pilot")])
    pilot = A[idx][:, idx]
    return dict(A=A, B=B, Acl=Acl, Bcl=Bcl, Aol=Aol, Bol=Bol, Col=Col, Cy=Cy, pilot=pilot, ok=ok)


def linearise(params, inputs: ClosedLoopInputs = ClosedLoopInputs(), *, loop: ClosedLoop | None = None,
              t0: float = 0.0) -> Linearisation:
    """The loop's exact small-signal sampled-data model about its trim at ``t0`` (command held there)."""
    loop = ClosedLoop() if loop is None else loop
    m = _matrices(loop, as_arrays(params), as_arrays(inputs), jnp.asarray(t0, dtype=float))
    if not bool(m["ok"]):
        raise RuntimeError("the closed-loop trim did not converge: no linearisation")
    cy = m["Cy"]
    names = tuple(sorted(cy))
    return Linearisation(
        period=loop.period, A=np.asarray(m["A"]), B=np.asarray(m["B"]), Acl=np.asarray(m["Acl"]),
        Bcl=np.asarray(m["Bcl"]), Aol=np.asarray(m["Aol"]), Bol=np.asarray(m["Bol"]), Col=np.asarray(m["Col"]),
        Cy=np.stack([np.asarray(cy[k]) for k in names]), output_names=names, pilot_block=np.asarray(m["pilot"]),
    )
