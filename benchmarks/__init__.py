"""The benchmark scripts, each run as ``python benchmarks/NAME.py`` (its docstring says what it measures;
docs/benchmarks.md holds the figures), and what they share as modules: :mod:`benchmarks.casadi_jaxpr`,
the JAX-to-CasADi transcription the peer benchmark and its tests use. Importable as a package from
the repository's root (pytest's ``pythonpath``)."""
