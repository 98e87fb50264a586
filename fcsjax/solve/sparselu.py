"""A sparse LU of W = I / (h gamma) - J with its structure fixed at trace time, for batches.

Under ``vmap``, LAPACK factorises one small matrix after another: 14 us per sample for the rig's
39 x 39 W and 51 us for the active-active plant's 76 x 76, whatever the batch. But W is sparse
(370 structural nonzeros of 76 x 76, the diagonal included) and, in a minimum-degree order, its LU
fills in only a little: the active-active plant's factors hold 462 entries (the symmetrised
pattern's 430 and their fill) and cost 739 multiply-adds and 193 divisions. This module
plans that LU once per sparsity pattern (in numpy, at trace time) and runs it as a few vectorised
gathers and scatters per level of the elimination tree, with the triangular solves by levels too:
tens of array operations per factorisation or solve, each over the whole batch.

The pivots are W's diagonal entries in that order, without row exchanges, so the plan can be fixed.
Every factorisation is checked: :func:`factor` solves W x = W 1 with it and reports ``ok`` False
unless every component of x is within :data:`PROBE_TOL` of 1 (a zero or non-finite pivot, or growth
that spoils the solve, fails it). The Rosenbrock step then rejects the step (an infinite error
estimate), and the shorter step's W, nearer I / (h gamma), is diagonally dominant, where elimination
without exchanges is stable. The check costs one more solve per factorisation. Alone (no batch) the many small operations cost more than LAPACK's one
call, so single solves keep the dense LU (``SolverConfig(batched=False)``).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

# The check of each factorisation: the solve of W x = W 1 within this of 1 in every component. A
# backward-stable solve errs by about cond(W) eps: at most 5e-9 for the plants' W up to cond 2e7.
PROBE_TOL = 1e-7


def minimum_degree(pat: np.ndarray) -> np.ndarray:
    """A minimum-degree elimination order of the symmetrised pattern (ties to the lowest index)."""
    n = pat.shape[0]
    g = pat | pat.T
    np.fill_diagonal(g, False)
    alive = np.ones(n, bool)
    order = []
    for _ in range(n):
        deg = np.where(alive, (g & alive).sum(1), n + 1)
        v = int(np.argmin(deg))
        order.append(v)
        nb = np.nonzero(g[v] & alive)[0]
        g[np.ix_(nb, nb)] = True
        np.fill_diagonal(g, False)
        alive[v] = False
    return np.asarray(order)


def symbolic_fill(pat: np.ndarray) -> np.ndarray:
    """The pattern of L + U for Gaussian elimination in the given order without exchanges, symmetrised."""
    s = pat | pat.T | np.eye(pat.shape[0], dtype=bool)
    for k in range(s.shape[0]):
        nb = np.nonzero(s[k + 1:, k])[0] + k + 1
        s[np.ix_(nb, nb)] = True
    return s


def _padded(groups, n_pad_pos, n_pad_col):
    """Per level: rows (r,), and (r, d) arrays of value positions and columns, padded with zero slots."""
    out = []
    for rows, deps in groups:
        d = max((len(x) for x in deps), default=0)
        pos = np.full((len(rows), max(d, 1)), n_pad_pos, np.int32)
        col = np.full((len(rows), max(d, 1)), n_pad_col, np.int32)
        for r, dep in enumerate(deps):
            for c, (p, j) in enumerate(dep):
                pos[r, c], col[r, c] = p, j
        out.append((np.asarray(rows, np.int32), pos, col))
    return tuple(out)


@dataclasses.dataclass(frozen=True, eq=False)
class Plan:
    """The static plan of the LU and its solves (numpy index arrays; see :func:`plan`)."""

    n: int
    order: np.ndarray  # elimination order: permuted index i is original index order[i]
    where: np.ndarray  # inverse of order
    gather: np.ndarray  # (nnz,) flat positions in the dense matrix of the stored entries
    diag: np.ndarray  # (n,) positions of the pivots
    lu_levels: tuple  # per level of the elimination tree: (l_pos, l_div, target, l, u)
    l_solve: tuple  # levels of L y = b: (rows, value positions, columns)
    u_solve: tuple  # levels of U x = y, from the last row
    ut_solve: tuple  # levels of U^T z = b
    lt_solve: tuple  # levels of L^T x = z

    @property
    def nnz(self) -> int:
        return int(self.gather.size)

    @property
    def n_ops(self) -> tuple[int, int]:
        """Levels of the factorisation and of one solve (what sets the count of array operations)."""
        return len(self.lu_levels), len(self.l_solve) + len(self.u_solve)


def plan(pat: np.ndarray) -> Plan:
    """The LU plan for matrices with structural pattern ``pat`` (n x n bool; the diagonal is added)."""
    pat = np.asarray(pat, bool)
    n = pat.shape[0]
    order = minimum_degree(pat | np.eye(n, dtype=bool))
    where = np.empty(n, np.int64)
    where[order] = np.arange(n)
    s = symbolic_fill(pat[np.ix_(order, order)])
    rows, cols = np.nonzero(s)
    nnz = rows.size
    pos = -np.ones((n, n), np.int64)
    pos[rows, cols] = np.arange(nnz)
    gather = (order[rows] * n + order[cols]).astype(np.int32)

    # The elimination tree of the (symmetric) filled pattern: pivot j's entries are only changed by its
    # descendants, so the pivots of one level (by height) are eliminated together.
    parent = np.array([np.argmax(s[j + 1:, j]) + j + 1 if s[j + 1:, j].any() else -1 for j in range(n)])
    height = np.zeros(n, np.int64)
    for j in range(n):
        if parent[j] >= 0:
            height[parent[j]] = max(height[parent[j]], height[j] + 1)
    lu_levels = []
    for lev in range(height.max() + 1):
        l_pos, l_div, target, lv, uv = [], [], [], [], []
        for j in np.nonzero(height == lev)[0]:
            below = np.nonzero(s[j + 1:, j])[0] + j + 1
            right = np.nonzero(s[j, j + 1:])[0] + j + 1
            l_pos += list(pos[below, j])
            l_div += [pos[j, j]] * below.size
            for i in below:
                target += list(pos[i, right])
                lv += [pos[i, j]] * right.size
                uv += list(pos[j, right])
        lu_levels.append(tuple(np.asarray(x, np.int32) for x in (l_pos, l_div, target, lv, uv)))

    def levels(deps_of, reverse):
        idx = range(n - 1, -1, -1) if reverse else range(n)
        lev = np.zeros(n, np.int64)
        for i in idx:
            lev[i] = 1 + max((lev[j] for _, j in deps_of(i)), default=-1)
        return _padded([(list(np.nonzero(lev == k)[0]), [deps_of(i) for i in np.nonzero(lev == k)[0]])
                        for k in range(lev.max() + 1)], nnz, n)

    lower_cols = [np.nonzero(s[i, :i])[0] for i in range(n)]
    upper_cols = [np.nonzero(s[i, i + 1:])[0] + i + 1 for i in range(n)]
    return Plan(
        n=n, order=order, where=where, gather=gather, diag=pos[np.arange(n), np.arange(n)].astype(np.int32),
        lu_levels=tuple(lu_levels),
        l_solve=levels(lambda i: [(pos[i, j], j) for j in lower_cols[i]], False),
        u_solve=levels(lambda i: [(pos[i, k], k) for k in upper_cols[i]], True),
        ut_solve=levels(lambda i: [(pos[j, i], j) for j in lower_cols[i]], False),
        lt_solve=levels(lambda i: [(pos[k, i], k) for k in upper_cols[i]], True),
    )


_PLANS: dict = {}


def plan_for(pat: np.ndarray) -> Plan:
    """:func:`plan`, remembered per pattern (a program traced again does not plan again)."""
    pat = np.asarray(pat, bool)
    key = (pat.shape, np.packbits(pat).tobytes())
    if key not in _PLANS:
        _PLANS[key] = plan(pat)
    return _PLANS[key]


class Factors(NamedTuple):
    vals: jax.Array  # L (unit diagonal, not stored) and U in the plan's order, then a zero slot
    ok: jax.Array  # the probe's check passed (where not, vals are the identity's: solves stay finite)


def factor(p: Plan, w) -> Factors:
    """The LU of dense ``w`` (n x n) by plan ``p``, checked on the probe W x = W 1."""
    vals = jnp.concatenate([w.reshape(-1)[p.gather], jnp.zeros((1,), w.dtype)])
    for l_pos, l_div, target, lv, uv in p.lu_levels:
        if l_pos.size:
            vals = vals.at[l_pos].set(vals[l_pos] / vals[l_div])
        if target.size:
            vals = vals.at[target].add(-vals[lv] * vals[uv])
    x = solve(p, Factors(vals, None), jnp.sum(w, axis=1))
    ok = jnp.all(jnp.abs(x - 1) <= PROBE_TOL)  # False for NaN too
    identity = jnp.zeros_like(vals).at[p.diag].set(1)
    return Factors(jnp.where(ok, vals, identity), ok)


def _sweep(levels, vals, b, diag=None):
    x = jnp.concatenate([b, jnp.zeros((1,), b.dtype)])
    for rows, pos, col in levels:
        r = x[rows] - jnp.sum(vals[pos] * x[col], axis=1)
        x = x.at[rows].set(r if diag is None else r / vals[diag[rows]])
    return x[:-1]


def solve(p: Plan, factors, b, trans: int = 0):
    """Solve ``w x = b`` (``trans`` 1: ``w^T x = b``) with :func:`factor`'s factors of ``w``."""
    vals = factors.vals
    bp = b[p.order]
    if trans == 0:
        xp = _sweep(p.u_solve, vals, _sweep(p.l_solve, vals, bp), p.diag)
    else:
        xp = _sweep(p.lt_solve, vals, _sweep(p.ut_solve, vals, bp, p.diag))
    return xp[p.where]
