"""The blocks of the paper's Fig. 3-1, each a set of pure functions of (parameters, state, inputs).

No solver logic lives here; :mod:`fcsjax.physics.system` assembles the blocks into a vector field.
"""
