"""Monte Carlo of actuator tolerances: force-fight load statistics, vmapped over samples and sharded.

The two actuators of an active-active surface never match. A *tolerance file* (TOML) says how each
parameter of each actuator scatters; :func:`run_montecarlo` draws ``n`` parameter sets, runs one
*scenario* (the closed-loop step, a sine, or a sweep of sines) on each with the full nonlinear
sampled-data loop of :mod:`fcsjax.solve.closed_loop`, vmapped over the samples in chunks and sharded over
every JAX device, and reduces the histories to per-sample metrics (force fight, lug loads, surface
error, chamber pressures, rainflow/Miner fatigue of the lug loads) and to their statistics and
sensitivities. ``fcsjax montecarlo TOLERANCES.toml --n N --scenario NAME --out DIR``
(:mod:`fcsjax.cli.montecarlo`) runs it.

Scenarios (all start from the closed-loop trim): ``step``, the command step of ``angle`` at 0.1 s with
a hinge moment step of ``load`` times the design hinge moment, for ``duration``; ``sine``, a sine
command; ``sweep``, sines at ``count`` log-spaced frequencies from ``f_min`` to ``f_max``, vmapped over
the frequencies as well as the samples. Force-fight amplitude at a frequency is the least-squares
sine fit over the record's last whole periods (at least 40 % of it, or the last 75 % of the record for
periods longer than that).

Memory per chunk: the vmapped loop keeps every sample's state and lane signals at every sample
instant and its outputs after, about 80 floats per instant, i.e. ~1 MB per sample for the 1.5 s step
(1501 instants), plus the solver's working arrays; :data:`DEFAULT_CHUNK` samples per device bound a
chunk at some tens of MB (XLA's own accounting, ``benchmarks/montecarlo.py``),
independent of ``n`` (100,000 samples are 100,000 / chunk sequential chunks; only the per-sample
metrics are kept in memory).

Beyond one machine: start the same command on every host with JAX's multi-host runtime initialised
first (``jax.distributed.initialize(coordinator_address="host0:1234", num_processes=P, process_id=i)``,
or without arguments under SLURM / Cloud TPU, where JAX finds them itself), e.g. ``python -c "import
jax; jax.distributed.initialize(); from fcsjax.cli import main; main()" montecarlo ...`` on each host.
On CPUs, set ``jax.config.update("jax_cpu_collectives_implementation", "gloo")`` first.
``jax.devices()`` then lists every device of every host, and each chunk is one SPMD program over
all of them (every process draws the same samples from the seed, and each device gets its rows);
results are gathered with ``multihost_utils.process_allgather`` and only process 0 writes files
(``DIR`` on a shared file system). Tested with two ``jax.distributed`` processes on one machine
(``tests/test_montecarlo.py``, slow) and with two CPU host devices in one process.

The room: :mod:`~fcsjax.montecarlo.spec` (the tolerance file), :mod:`~fcsjax.montecarlo.sampling`,
:mod:`~fcsjax.montecarlo.programs` (the vmapped, sharded device programs),
:mod:`~fcsjax.montecarlo.run` (chunks and resume), :mod:`~fcsjax.montecarlo.results` (statistics and
sensitivities) and :mod:`~fcsjax.montecarlo.output` (files and plots). The tolerance file's form:
``docs/montecarlo.md``.
"""

from fcsjax.montecarlo.output import plot_results, read_table, write_results, write_table
from fcsjax.montecarlo.programs import (
                                        DEFAULT_CHUNK,
                                        TOLERANCE,
                                        batch_params,
                                        default_chunk_size,
                                        devices,
                                        metrics,
                                        program,
                                        scenario_inputs,
                                        simulate_chunk,
                                        solver_config,
)
from fcsjax.montecarlo.results import FAILURES, METRICS, agreement, sensitivities, src, stats, summarise
from fcsjax.montecarlo.run import progress_bar, run_montecarlo
from fcsjax.montecarlo.sampling import sample, unit_samples
from fcsjax.montecarlo.spec import (
                                        DEFAULT_TOLERANCES_TOML,
                                        DISTRIBUTIONS,
                                        METHODS,
                                        SCENARIOS,
                                        MonteCarloError,
                                        Scenario,
                                        Spec,
                                        ToleranceError,
                                        Variable,
                                        load_tolerances,
                                        loads,
)

__all__ = [
    "DEFAULT_CHUNK", "DEFAULT_TOLERANCES_TOML", "DISTRIBUTIONS", "FAILURES", "METHODS", "METRICS", "SCENARIOS",
    "TOLERANCE", "MonteCarloError", "Scenario", "Spec", "ToleranceError", "Variable", "agreement", "batch_params",
    "default_chunk_size", "devices", "load_tolerances", "loads", "metrics", "plot_results", "program", "progress_bar",
    "read_table", "run_montecarlo", "sample", "scenario_inputs", "sensitivities", "simulate_chunk", "solver_config", "src",
    "stats", "summarise", "unit_samples", "write_results", "write_table",
]
