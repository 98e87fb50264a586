"""Benchmark of the Monte Carlo of actuator tolerances (:mod:`fcsjax.montecarlo`).

    python benchmarks/montecarlo.py [--n 1000] [--chunk-size K] [--json PATH] [--host-devices 1,2 [--processes 2]]

``montecarlo_section()`` runs ``n`` samples (default 1000) of the 1.5 s closed-loop +15 deg step with the
built-in tolerances (no output folder, no gradients: the force-fight statistics only) and returns:

- ``mc1000_s``: wall time of the run of ``n`` samples once compiled (the first chunk's compile excluded:
  its compile time is measured by a warm-up chunk first and reported as ``mc_compile_s``); where
  ``n`` < 1000 it is the measured per-sample time times 1000 and ``mc1000_extrapolated`` is True;
- ``mc_per_sample_s``: per-sample time in the batch (median chunk time / chunk size);
- ``mc_single_s``: one unbatched call of the same step (``simulate_closed_loop``, compiled, median of 3);
- ``mc_batch_ratio``: ``mc_per_sample_s / mc_single_s``;
- ``mc_chunk_size``, ``mc_devices``, ``mc_failed``;
- ``mc_peak_memory_per_chunk_mb``: XLA's own buffer accounting of the compiled chunk program
  (``compiled.memory_analysis()``: arguments + outputs + temporaries, per device), the memory a chunk
  needs whatever ``n`` is; ``mc_rss_growth_mb``: the growth of the process's peak RSS
  (``resource.getrusage``) over the timed run, which stays near zero once the first chunk has run if
  memory is bounded per chunk (100,000 samples then need the same memory as 1000).

``--host-devices 1,2`` runs the same section once per count in a fresh process with that many CPU host
devices (``XLA_FLAGS=--xla_force_host_platform_device_count=K``, the default chunk of 64 samples per
device, so one SPMD program runs every device's 64 at once) and writes ``mc1000_s_host_devices_K``,
``mc_compile_s_host_devices_K``, ``mc_per_sample_s_host_devices_K`` and
``mc_force_fight_peak_p99_N_host_devices_K`` for each, and ``mc_host_devices_ratio``: the last count's
``mc1000_s`` over the first's (the issue asks two host devices for at most 0.65x one).

``--processes P`` (with ``--host-devices``) runs the section once more as P ``jax.distributed`` processes
on this machine (coordinator on localhost, one host device and one XLA thread each: the multi-host
path, each process a host) and writes ``mc1000_s_processes_P``, ``mc_compile_s_processes_P``,
``mc_per_sample_s_processes_P``, ``mc_force_fight_peak_p99_N_processes_P`` and ``mc_processes_ratio``
(over the first host-device count's ``mc1000_s``).
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import time

import jax
import numpy as np


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


def _chunk_memory_mb(spec, sc, chunk_size) -> float | None:
    from fcsjax import montecarlo as mc
    from fcsjax.physics.params import as_arrays
    from fcsjax.solve.closed_loop import ClosedLoop, samples

    loop = ClosedLoop()
    nd = len(jax.devices())
    batch = mc.batch_params(spec, np.tile(spec.nominal_values(), (chunk_size // nd, 1)))
    prog = mc.program("chunk", loop, samples(loop, sc.duration), mc.solver_config(), sc.name, sc.duration)
    try:
        m = prog.lower(batch, as_arrays(spec.nominal), as_arrays(mc.scenario_inputs(sc, spec.nominal))) \
            .compile().memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend reports it
        return None
    if m is None:
        return None
    total = m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes - m.alias_size_in_bytes
    return total / 2**20


def montecarlo_section(n: int = 1000, chunk_size: int | None = None, progress=None) -> dict:
    from fcsjax import montecarlo as mc
    from fcsjax.files.cache import enable_compilation_cache
    from fcsjax.solve.closed_loop import simulate_closed_loop

    enable_compilation_cache()
    spec = mc.load_tolerances()
    sc = spec.scenario("step")
    nd = len(jax.devices())
    chunk_size = mc.default_chunk_size(sc, nd) if chunk_size is None else chunk_size

    inputs = mc.scenario_inputs(sc, spec.nominal)
    jax.block_until_ready(simulate_closed_loop(spec.nominal, inputs, sc.duration, config=mc.solver_config()).outputs)
    singles = []
    for _ in range(3):
        t = time.perf_counter()
        jax.block_until_ready(simulate_closed_loop(spec.nominal, inputs, sc.duration, config=mc.solver_config()).outputs)
        singles.append(time.perf_counter() - t)
    single = statistics.median(singles)

    t = time.perf_counter()  # warm-up: compile the chunk program (and run one chunk)
    mc.run_montecarlo(spec, chunk_size, "step", None, chunk_size=chunk_size, gradients=False, progress=None)
    warm = time.perf_counter() - t
    rss0 = _rss_mb()
    t = time.perf_counter()
    res = mc.run_montecarlo(spec, n, "step", None, chunk_size=chunk_size, gradients=False, progress=progress)
    wall = time.perf_counter() - t
    rss1 = _rss_mb()
    s = res["summary"]
    per_sample = s["per_sample_s"]
    mem = _chunk_memory_mb(spec, sc, chunk_size)
    return dict(
        mc1000_s=wall if n == 1000 else per_sample * 1000, mc1000_extrapolated=n != 1000, mc_n=n, mc_wall_s=wall,
        mc_per_sample_s=per_sample, mc_single_s=single, mc_batch_ratio=per_sample / single,
        mc_chunk_size=chunk_size, mc_devices=nd, mc_failed=s["failed"], mc_compile_s=warm - per_sample * chunk_size,
        mc_peak_memory_per_chunk_mb=mem, mc_rss_growth_mb=rss1 - rss0, mc_rss_peak_mb=rss1,
        mc_force_fight_peak_p99_N=s["force_fight_peak_N"]["p99"],
    )


def host_devices_section(counts, n: int = 1000) -> dict:
    """:func:`montecarlo_section` once per host-device count, each in a fresh process."""
    import os
    import subprocess
    import sys
    import tempfile

    out: dict = {}
    for k in counts:
        env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={k}", "JAX_PLATFORMS": "cpu"}
        with tempfile.TemporaryDirectory() as d:
            path = os.path.join(d, "mc.json")
            subprocess.run([sys.executable, os.path.abspath(__file__), "--n", str(n), "--json", path], env=env,
                           check=True)
            with open(path) as fh:
                res = json.load(fh)
        if res["mc_devices"] != k:
            raise RuntimeError(f"asked for {k} host devices, the run saw {res['mc_devices']}")
        out.update(_keys(res, f"host_devices_{k}"))
    first, last = out[f"mc1000_s_host_devices_{counts[0]}"], out[f"mc1000_s_host_devices_{counts[-1]}"]
    out["mc_host_devices_ratio"] = last / first
    return out


def _keys(res: dict, suffix: str) -> dict:
    return {f"mc1000_s_{suffix}": res["mc1000_s"], f"mc_compile_s_{suffix}": res["mc_compile_s"],
            f"mc_per_sample_s_{suffix}": res["mc_per_sample_s"],
            f"mc_force_fight_peak_p99_N_{suffix}": res["mc_force_fight_peak_p99_N"]}


def processes_section(p: int, n: int = 1000) -> dict:
    """:func:`montecarlo_section` as ``p`` ``jax.distributed`` processes on this machine, one host device
    each (the first process's figures; every process runs the same chunks' programs on its rows)."""
    import os
    import socket
    import subprocess
    import sys
    import tempfile

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    from fcsjax.cli.montecarlo import one_device_env

    env = {k: v for k, v in one_device_env(os.environ).items() if k not in ("NPROC", "_FCSJAX_NPROC")}
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "mc.json")
        procs = [subprocess.Popen([sys.executable, os.path.abspath(__file__), "--n", str(n), "--json", path,
                                   "--worker", f"{port},{i},{p}"], env=env) for i in range(p)]
        codes = [q.wait() for q in procs]
        if any(codes):
            raise RuntimeError(f"a jax.distributed process failed (exit codes {codes})")
        with open(path) as fh:
            res = json.load(fh)
    if res["mc_devices"] != p:
        raise RuntimeError(f"asked for {p} processes, the run saw {res['mc_devices']} devices")
    return _keys(res, f"processes_{p}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--chunk-size", type=int, default=None)
    ap.add_argument("--json", default=None)
    ap.add_argument("--host-devices", default=None, metavar="K,K",
                    help="run once per count of CPU host devices, each in a fresh process (e.g. 1,2)")
    ap.add_argument("--processes", type=int, default=None, metavar="P",
                    help="with --host-devices: also run as P jax.distributed processes on this machine")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)  # port,process_id,num_processes
    args = ap.parse_args()
    if args.processes is not None and not args.host_devices:
        ap.error("--processes needs --host-devices (its ratio is over the first count's time)")
    if args.worker:
        port, pid, p = (int(x) for x in args.worker.split(","))
        import fcsjax  # noqa: F401  (before JAX starts: its thread pool, fcsjax._host_device_threads)

        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=p, process_id=pid)
        out = montecarlo_section(args.n)
        if pid != 0:
            return
    elif args.host_devices:
        counts = [int(k) for k in args.host_devices.split(",")]
        out = host_devices_section(counts, args.n)
        if args.processes is not None:
            out.update(processes_section(args.processes, args.n))
            out["mc_processes_ratio"] = (out[f"mc1000_s_processes_{args.processes}"]
                                         / out[f"mc1000_s_host_devices_{counts[0]}"])
    else:
        out = montecarlo_section(args.n, args.chunk_size,
                                 progress=__import__("fcsjax.montecarlo").montecarlo.progress_bar)
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w") as fh:
            fh.write(text + "\n")


if __name__ == "__main__":
    main()
