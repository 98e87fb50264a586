"""Model-error diagnostics of a fit: do the experiments agree, and are the residuals noise?

A fit can converge, with residual variance near 1 and small standard errors, on a model that lacks
something the records contain. Two checks, both from what the fit already computed (the normalised
residuals ``r`` and their exact Jacobian at the estimate; no further solve):

- **Consistency of the experiments** (:func:`consistency`). Each experiment's own estimate of the
  shared parameters is one Gauss-Newton step from the joint estimate on that experiment's rows alone
  (its own local parameters eliminated), with its own covariance. The score test of "one value fits
  all experiments" is ``Q = sum_k g_k^T (s^2 I_k)^+ g_k``, with ``g_k`` and ``I_k`` experiment k's
  gradient and information for the shared parameters at the joint estimate and ``s^2`` the fit's
  residual variance; under the hypothesis (and a converged fit) ``Q`` is chi-squared with
  ``sum_k rank I_k - rank sum_k I_k`` degrees of freedom. Where the model is linear in the parameters
  near the estimate, the step is the experiment's own refit and ``Q`` the weighted scatter of the
  experiments' estimates about the joint one. A record with entrained air that a constant bulk modulus
  fits with residual variance 1.06 is flagged here: its experiments' own moduli differ by many of
  their standard errors.
- **Whiteness of the residuals** (:func:`whiteness`), per experiment and channel: the Ljung-Box
  statistic of the normalised residual's autocorrelation over its first lags (chi-squared with that
  many degrees of freedom for white noise; the few fitted parameters are not subtracted), the lag-1
  autocorrelation and the frequency where the residual's spectrum peaks. A model error leaves a
  residual that follows the input, not noise.

Both flag at :data:`ALPHA` (a true model is flagged one fit in a thousand).
"""

from __future__ import annotations

import numpy as np

ALPHA = 1e-3  # significance of the flags: a p-value below it says the model does not explain the data
MAX_LAGS = 20  # Ljung-Box lags (fewer for a record shorter than 5 MAX_LAGS samples)
RANK_RTOL = 1e-10  # eigenvalues of an information matrix below this of its largest are "not seen"


def _chi2_sf(q: float, dof: int) -> float:
    from scipy.stats import chi2

    return float(chi2.sf(q, dof)) if dof > 0 else float("nan")


def _pinv_rank(info: np.ndarray, tol: float) -> tuple[np.ndarray, int, np.ndarray]:
    """Pseudo-inverse, rank and the mask of "seen" parameters of a symmetric information matrix
    (eigenvalues at or below ``tol`` dropped; a parameter with weight on a dropped direction is unseen)."""
    w, v = np.linalg.eigh(info)
    keep = w > tol
    pinv = (v[:, keep] / w[keep]) @ v[:, keep].T
    seen = np.all(np.abs(v[:, ~keep]) < 0.1, axis=1) if np.any(~keep) else np.ones(info.shape[0], bool)
    return pinv, int(np.count_nonzero(keep)), seen


def consistency(jac_x, r, x, s2, rows, local_columns, n_shared, names, experiment_names, converged=True) -> dict:
    """The experiments' own estimates of the shared parameters and the score test of their agreement.

    ``jac_x`` (n, p): the residuals' Jacobian per SI unit of each fitted parameter (shared first);
    ``r`` (n,) the normalised residuals at the estimate ``x`` (p,); ``s2`` the residual variance;
    ``rows[k]`` the slice of experiment k's residuals, ``local_columns[k]`` its own parameters' columns.
    Returns a JSON-ready dict: ``applicable`` (two or more experiments and a shared parameter),
    ``statistic``, ``dof``, ``p_value``, ``consistent``, per experiment its estimates and standard
    errors (None where it does not determine a parameter) and ``z`` (its difference from the joint
    estimate over that difference's standard error), and ``worst`` (parameter, experiment, z).
    """
    k_exp = len(rows)
    if k_exp < 2 or n_shared == 0:
        why = "one experiment" if k_exp < 2 else "no shared parameter"
        return dict(applicable=False, why=f"{why}: nothing to compare")
    x = np.asarray(x, dtype=float)
    scale = np.where(x != 0, np.abs(x), 1.0)
    jac = np.asarray(jac_x, dtype=float) * scale  # per relative change of each parameter
    r = np.asarray(r, dtype=float)
    shared = np.arange(n_shared)
    infos, grads = [], []
    for sl, local in zip(rows, local_columns):
        a, rk = jac[sl][:, shared], r[sl]
        if len(local):  # eliminate the experiment's own parameters: project onto what they cannot explain
            b = jac[sl][:, list(local)]
            coef, *_ = np.linalg.lstsq(b, np.column_stack([a, rk]), rcond=None)
            proj = np.column_stack([a, rk]) - b @ coef
            a, rk = proj[:, :-1], proj[:, -1]
        infos.append(a.T @ a)
        grads.append(a.T @ rk)
    total = sum(infos)
    tol = RANK_RTOL * max(float(np.max(np.linalg.eigvalsh(total))), 1e-300)
    total_pinv, total_rank, _ = _pinv_rank(total, tol)
    se_joint = np.sqrt(np.clip(s2 * np.diag(total_pinv), 0, None)) * scale[:n_shared]
    q, ranks, per = 0.0, 0, {}
    worst = None
    for name, info, g in zip(experiment_names, infos, grads):
        pinv, rank, seen = _pinv_rank(info, tol)
        ranks += rank
        q += float(g @ pinv @ g) / s2
        step = -pinv @ g
        est = x[:n_shared] + scale[:n_shared] * step
        var = s2 * np.diag(pinv) * scale[:n_shared] ** 2
        se = np.sqrt(np.clip(var, 0, None))
        diff_var = np.clip(var - se_joint**2, 1e-300, None)
        z = (est - x[:n_shared]) / np.sqrt(diff_var)
        entry = {}
        for i, pname in enumerate(names[:n_shared]):
            if not seen[i]:
                entry[pname] = dict(estimate=None, std_error=None, z=None)
                continue
            entry[pname] = dict(estimate=float(est[i]), std_error=float(se[i]), z=float(z[i]))
            if worst is None or abs(z[i]) > abs(worst[2]):
                worst = (pname, name, float(z[i]))
        per[name] = entry
    dof = ranks - total_rank
    p = _chi2_sf(q, dof)
    return dict(applicable=dof > 0, statistic=q, dof=dof, p_value=p,
                consistent=bool(not (p < ALPHA)), alpha=ALPHA, converged=bool(converged),
                joint={pname: dict(estimate=float(x[i]), std_error=float(se_joint[i]))
                       for i, pname in enumerate(names[:n_shared])},
                experiments=per,
                worst=None if worst is None else dict(parameter=worst[0], experiment=worst[1], z=worst[2]))


def ljung_box(e: np.ndarray, lags: int) -> tuple[float, np.ndarray]:
    """Ljung-Box statistic of the series ``e`` over ``lags`` lags, and its autocorrelations 1..lags."""
    e = np.asarray(e, dtype=float)
    m = e.size
    d = e - e.mean()
    c0 = float(d @ d)
    if not c0 > 0:
        return 0.0, np.zeros(lags)
    rho = np.array([float(d[:-h] @ d[h:]) / c0 for h in range(1, lags + 1)])
    q = m * (m + 2) * float(np.sum(rho**2 / (m - np.arange(1, lags + 1))))
    return q, rho


def whiteness(residuals: np.ndarray, dt: float) -> dict:
    """Is one channel's normalised residual series white? Ljung-Box over :data:`MAX_LAGS` lags (fewer
    for short records), the lag-1 autocorrelation, and the frequency of the residual spectrum's peak."""
    e = np.asarray(residuals, dtype=float)
    m = e.size
    lags = max(1, min(MAX_LAGS, m // 5))
    q, rho = ljung_box(e, lags)
    p = _chi2_sf(q, lags)
    f, psd = spectrum(e, dt)
    peak = float(f[1:][np.argmax(psd[1:])]) if f.size > 1 else float("nan")
    return dict(ljung_box=q, lags=lags, p_value=p, white=bool(not (p < ALPHA)), lag1_autocorrelation=float(rho[0]),
                spectrum_peak_Hz=peak)


def spectrum(e: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Welch power spectral density of a residual series (segments of up to 256 samples, Hann window)."""
    from scipy.signal import welch

    e = np.asarray(e, dtype=float)
    return welch(e - e.mean(), fs=1.0 / dt, nperseg=min(256, e.size))
