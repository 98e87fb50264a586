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

This module re-exports the names a user touches first.
"""

import os as _os
import re as _re


def _host_device_threads(environ=_os.environ) -> None:
    """Give XLA's CPU thread pool more threads than host devices, where several are asked for.

    With ``--xla_force_host_platform_device_count=N`` (or ``JAX_NUM_CPU_DEVICES=N``) an SPMD program
    runs each device's share on a thread of XLA's intra-op pool, whose size is the core count unless
    ``NPROC`` says otherwise. jaxlib's batched LAPACK kernels split their batch over the same pool and
    block until it is done: with N devices on N cores every thread blocked in the trim's SVD and the
    program hung (jax 0.10.2, 2 host devices on 2 cores). The trim no longer uses an SVD
    (:mod:`fcsjax.solve.newton`); the batched LU the solver uses may share the pattern, so this stays.
    ``NPROC`` = cores + N leaves threads free; the extra threads mostly wait. It takes effect only if set
    before JAX starts its CPU backend
    (importing fcsjax first does that), and a value the user set is kept.
    """
    m = _re.search(r"--xla_force_host_platform_device_count=(\d+)", environ.get("XLA_FLAGS", ""))
    n = int(m.group(1)) if m else int(environ.get("JAX_NUM_CPU_DEVICES", "1") or 1)
    if n > 1 and "NPROC" not in environ and not _backend_started():
        environ["NPROC"] = str((_os.cpu_count() or 1) + n)


def _backend_started() -> bool:
    """Whether JAX has already started a backend in this process (then ``NPROC`` would come too late,
    and the Monte Carlo refuses to run several host devices rather than hang)."""
    import sys

    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge._backends)
    except (ImportError, AttributeError):
        return False


_host_device_threads()

import jax as _jax  # noqa: E402

_jax.config.update("jax_enable_x64", True)

from fcsjax.files.parameters import dumps as dumps_params, load as load_params, save as save_params  # noqa: E402
from fcsjax.physics.params import ParameterError, Params, get, replace  # noqa: E402
from fcsjax.physics.signals import NEVER, Chirp, Constant, Failures, Multisine, Sampled, Sequence, Sine, Step, Sum  # noqa: E402
from fcsjax.physics.system import ActiveActive, PlantInputs, Rig, RigInputs, RigParams  # noqa: E402
from fcsjax.solve.closed_loop import ClosedLoop, ClosedLoopInputs, simulate_closed_loop  # noqa: E402
from fcsjax.solve.linear import linearise  # noqa: E402
from fcsjax.solve.simulate import SolverConfig, Trajectory, equilibrium, simulate, solve_segment  # noqa: E402
from fcsjax.scenario import default_scenario, load_scenario  # noqa: E402

__version__ = "0.2.0"

__all__ = [
    "ActiveActive", "Chirp", "ClosedLoop", "ClosedLoopInputs", "Constant", "Failures", "Multisine", "NEVER",
    "ParameterError", "Params", "PlantInputs", "Rig", "RigInputs", "RigParams", "Sampled", "Sine", "SolverConfig",
    "Sequence", "Step", "Sum", "Trajectory", "__version__", "default_scenario", "dumps_params", "equilibrium", "get",
    "linearise", "load_params", "load_scenario", "replace", "save_params", "simulate", "simulate_closed_loop",
    "solve_segment",
]
