"""fcsjax: a differentiable simulator of an active-active hydraulic flight control actuation system.

The rooms, each importing only from those above it in this list:

- :mod:`fcsjax.physics`: units, parameter trees, input signals, the blocks of the paper's Fig. 3-1
  (:mod:`fcsjax.physics.components`), the flight control computer's lanes and the assembled plant.
- :mod:`fcsjax.files`: file formats shared by every command (TOML reading, parameter files, the
  bench-schema CSV, writing outputs atomically, the compilation cache).
- :mod:`fcsjax.solve`: the stiff solver, the plant's driver, the sampled-data closed loop, the
  linearisation and the scipy reference.
- :mod:`fcsjax.analysis`, :mod:`fcsjax.scenario`, :mod:`fcsjax.paper`, :mod:`fcsjax.montecarlo` and
  the separate package ``identification``: what users run.
- :mod:`fcsjax.cli`: the command line, one module per command.

This module re-exports the names a user touches first. Importing it as the ``fcsjax`` command notes
Ctrl-C and SIGTERM until the command line takes them over (:mod:`fcsjax.interrupts`). Importing it
has two process-wide effects, both read by JAX: it turns on 64-bit floats (``jax_enable_x64``; the stiff solver needs them, with
pressures of 2e7 Pa beside leak flows of 1e-9 m^3/s in one state), and, where JAX has not been
imported yet, it sizes XLA's CPU thread pool (``NPROC``, :func:`_host_device_threads` says why).
"""

import os as _os
import re as _re


def _host_device_threads(environ=_os.environ) -> None:
    """Size XLA's CPU thread pool (``NPROC``, read when JAX starts its CPU backend) for fcsjax's programs.

    One host device (the default): one thread. fcsjax's programs are loops of many small operations
    (a solver step is hundreds of kernels on vectors of tens of states), which XLA's CPU runtime may
    spread over the pool's threads; on 2 cores they ran faster on one thread than on two (the cause not
    traced further; most likely the handoffs between threads cost more than the kernels). Measured
    (2026-12-24, 2 cores, fresh processes in turn, docs/benchmarks.md): the peer benchmark's rig
    forward run 23.7-24.6 ms against 46.1-50.0 ms, its trajectory + 3-column Jacobian 68-70 ms against
    104-107 ms, the active-active open-loop scenario 147-148 ms against 169-222 ms, one closed-loop run
    of the Monte Carlo's step 0.114 s against 0.165 s; a Monte Carlo chunk and the example fit as fast
    either way. Compile times do not change.

    Several host devices (``--xla_force_host_platform_device_count=N`` or ``JAX_NUM_CPU_DEVICES=N``): an
    SPMD program runs each device's share on a thread of the pool, and jaxlib's batched LAPACK kernels
    split their batch over the same pool and block until it is done: with N devices on N threads
    every thread blocked in the trim's SVD and the program hung (jax 0.10.2, 2 host devices on 2 cores).
    The trim no longer uses an SVD (:mod:`fcsjax.solve.newton`); the batched LU the solver uses may
    share the pattern, so ``NPROC`` = N + 1, one thread more than devices. (It was cores + N until
    2026-12-24; the Monte Carlo's 1000 samples on 2 host devices took 20.1 and 20.6 s with 3 threads
    against 22.4, 22.9 and 24.0 s with 4, docs/benchmarks.md.)

    It takes effect only if set before JAX starts its CPU backend, so it is set only where JAX has not
    been imported yet (importing fcsjax first does that; JAX offers no public query of whether its
    backend has started, and a pool size set after it started would mislead
    :func:`fcsjax.montecarlo.programs.check_host_threads`). Where JAX came first, XLA keeps its default
    (one thread per core): set ``NPROC=1`` in the environment, or import fcsjax first, for the speed
    above. A value the user set is kept; one that fcsjax set in a parent process (which passed its
    environment on) is worked out afresh for this process's devices.
    """
    import sys

    ours = environ.get("_FCSJAX_NPROC")
    if ours is not None and environ.get("NPROC") == ours:
        del environ["NPROC"]
    m = _re.search(r"--xla_force_host_platform_device_count=(\d+)", environ.get("XLA_FLAGS", ""))
    n = int(m.group(1)) if m else int(environ.get("JAX_NUM_CPU_DEVICES", "1") or 1)
    if "NPROC" not in environ and "jax" not in sys.modules:
        environ["NPROC"] = environ["_FCSJAX_NPROC"] = str(n + 1) if n > 1 else "1"


_host_device_threads()

from fcsjax.interrupts import defer_while_starting as _defer_while_starting  # noqa: E402 - before JAX

_defer_while_starting()

import jax as _jax  # noqa: E402

_jax.config.update("jax_enable_x64", True)

from fcsjax.files.parameters import dumps as dumps_params, load as load_params, save as save_params  # noqa: E402
from fcsjax.physics.params import ParameterError, Params, get, replace  # noqa: E402
from fcsjax.physics.signals import NEVER, Chirp, Constant, Failures, Multisine, Sampled, Sequence, Sine, Step, Sum  # noqa: E402
from fcsjax.physics.system import ActiveActive, PlantInputs, Rig, RigInputs, RigParams  # noqa: E402
from fcsjax.scenario import default_scenario, load_scenario  # noqa: E402
from fcsjax.solve.closed_loop import ClosedLoop, ClosedLoopInputs, simulate_closed_loop  # noqa: E402
from fcsjax.solve.linear import linearise  # noqa: E402
from fcsjax.solve.simulate import SolverConfig, Trajectory, equilibrium, simulate, solve_segment  # noqa: E402

__version__ = "0.2.0"

__all__ = [
    "ActiveActive", "Chirp", "ClosedLoop", "ClosedLoopInputs", "Constant", "Failures", "Multisine", "NEVER",
    "ParameterError", "Params", "PlantInputs", "Rig", "RigInputs", "RigParams", "Sampled", "Sine", "SolverConfig",
    "Sequence", "Step", "Sum", "Trajectory", "__version__", "default_scenario", "dumps_params", "equilibrium", "get",
    "linearise", "load_params", "load_scenario", "replace", "save_params", "simulate", "simulate_closed_loop",
    "solve_segment",
]
