"""Solving the physics: the stiff solver, the driver and the closed loop.

- :mod:`~fcsjax.solve.rosenbrock`: the L-stable Rosenbrock methods Rodas3 (the sampled closed loop's
  default) and the W-method ROS34PW2 (the open loop's, and wherever forward-mode derivatives are taken),
  in diffrax's solver interface.
- :mod:`~fcsjax.solve.simulate`: the one driver of ``diffrax.diffeqsolve`` (solver settings,
  trajectories, equilibria, the scaled vector field).
- :mod:`~fcsjax.solve.adjoint`: reverse mode of an open-loop ROS34PW2 solve, by its discrete adjoint.
- :mod:`~fcsjax.solve.closed_loop`: the sampled-data loop of the plant and the lanes, with its trim.
- :mod:`~fcsjax.solve.linear`: linearisation of the loop at its trim, frequency responses.
- :mod:`~fcsjax.solve.reference`: the same closed loop stepped by scipy's ``solve_ivp``, for tests.
"""
