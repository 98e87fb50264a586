"""The criteria of the Fisher information a design maximises."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from identification.design.space import CRITERIA, SHARPNESS

# --------------------------------------------------------------------------------------------------
# Criteria
# --------------------------------------------------------------------------------------------------


def criterion(info, name: str, smooth: bool = False):
    """The criterion ``name`` of a Fisher information on relative parameters, larger is better:
    D ``log det M``, A ``-trace M^-1``, E ``lambda_min(M)``, MV (minimax variance) minus the largest
    standard error ``-max_i sqrt((M^-1)_ii)``: with ``relative_to = "baseline"`` the worst ratio of a
    parameter's error to the baseline test's. ``smooth``: MV's maximum as a log-sum-exp of the log
    errors (an upper bound within ``log(p) / SHARPNESS``, relative), for the optimisers' gradients."""
    if name == "MV":
        log_se = 0.5 * jnp.log(jnp.diag(jnp.linalg.inv(info)))
        if smooth:
            return -jnp.exp(jax.nn.logsumexp(SHARPNESS * log_se) / SHARPNESS)
        return -jnp.exp(jnp.max(log_se))
    if name == "D":
        return jnp.linalg.slogdet(info)[1]
    if name == "A":
        return -jnp.trace(jnp.linalg.inv(info))
    if name == "E":
        return jnp.linalg.eigvalsh(info)[0]
    raise ValueError(f"unknown criterion {name!r} (one of {', '.join(CRITERIA)})")


CRITERION_DEFINITIONS = {"D": "log det M", "A": "-trace M^-1", "E": "smallest eigenvalue of M",
                         "MV": "-max_i sqrt((M^-1)_ii), the largest standard error, negated"}
