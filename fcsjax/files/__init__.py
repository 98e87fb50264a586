"""File formats and file handling shared by every command.

- :mod:`~fcsjax.files.toml`: reading a TOML input file with one-line errors (the base of every reader).
- :mod:`~fcsjax.files.parameters`: parameter files (TOML with units).
- :mod:`~fcsjax.files.records`: the bench-schema CSV (``name [unit]`` columns) and overview plots.
- :mod:`~fcsjax.files.output`: the output-folder helper and the atomic file writers.
- :mod:`~fcsjax.files.cache`: the compilation cache and the cacheable error checks of the commands.
"""
