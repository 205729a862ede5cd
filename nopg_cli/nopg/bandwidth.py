"""Automatic kernel bandwidths: Silverman, cross-validation, and the action-width criterion.

1. Silverman's multivariate rule per dimension is the start.
2. One factor for the state block and one for the action block scale them, chosen by
   5-fold cross-validation of the held-out log-likelihood of the joint (s, a) product KDE
   (shuffled folds, coordinate ascent over factors in (0, 1.5] as in thesis §5), never
   below a floor, so never zero.
3. The action block then takes one shape relative to the action bounds
   (``isotropic_actions``).
4. Likelihood-optimal action bandwidths are too narrow for a useful gradient: with a few
   distinct demonstrated actions, ε becomes a hard nearest-action switch whose derivative
   is ~0 almost everywhere (why the thesis multiplies them by 20–50). ``action_widening``
   picks, per action dimension, the smallest widening c ≥ 1 for which a *typical* action —
   uniform in the bounds — keeps at least ``rho`` of the effective number of neighbours the
   state kernel alone gives each next state: ESS(ψφ_c) ≥ ρ·ESS(ψ), median over rows,
   ESS(w) = (Σw)²/Σw².
"""

from __future__ import annotations

import math

import numpy as np
import torch

from nopg_cli.nopg.kernels import log_gauss

CV_FACTORS = np.linspace(0.05, 1.5, 30)
MAX_CV_POINTS = 1500


def silverman(x: np.ndarray) -> np.ndarray:
    """(d,) Silverman's rule for a d-dimensional KDE of x (n, d); constant dims get 0."""
    n, d = x.shape
    sigma = x.std(axis=0, ddof=1) if n > 1 else np.zeros(d)
    iqr = np.subtract(*np.percentile(x, [75, 25], axis=0)) / 1.349
    spread = np.where(iqr > 0, np.minimum(sigma, iqr), sigma)
    return spread * (4.0 / ((d + 2) * max(n, 2))) ** (1.0 / (d + 4))


def floor_bandwidths(h: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Replace zero or tiny bandwidths: a constant dimension gets 1.0 (its kernel is then a
    constant factor that cancels in every normalised weight), others at least 1e-3 of their
    range."""
    span = x.max(axis=0) - x.min(axis=0)
    out = np.where(span > 0, np.maximum(h, 1e-3 * span), 1.0)
    return out.astype(np.float64)


def block_scores(
    x: np.ndarray, base: np.ndarray, factors: np.ndarray, block: tuple[int, int], folds: np.ndarray
) -> np.ndarray:
    """(len(CV_FACTORS),) mean held-out log-likelihood of the product KDE, by ``folds`` (n,),
    for each factor on columns ``block`` of x (n, d), the other columns at ``base * factors``
    (floored as ``floor_bandwidths`` does).

    The pairwise differences and the other columns' squared distances are computed once per
    chunk, not once per factor (30 factors). Against a plain per-factor evaluation
    (``tests/test_nopg_math.py``'s reference) only the summation order of the squared
    distances differs (the block's columns are added last), a last-bit change; the factors
    chosen on the benchmarks' data are the same.
    """
    a, b = block
    xt = torch.as_tensor(x, dtype=torch.float64)
    d = x.shape[1]
    rest = np.r_[0:a, b:d]
    h_now = torch.as_tensor(floor_bandwidths(base * factors, x), dtype=torch.float64)
    trials = []
    for f in CV_FACTORS:
        trial = factors.copy()
        trial[a:b] = f
        trials.append(torch.as_tensor(floor_bandwidths(base * trial, x), dtype=torch.float64))
    const = [float(torch.log(h).sum()) + 0.5 * d * math.log(2 * math.pi) for h in trials]
    scores = np.zeros(len(CV_FACTORS))
    for f in np.unique(folds):
        test, train = xt[folds == f], xt[folds != f]
        log_m = np.log(len(train))
        for chunk in torch.split(test, 256):
            diff = chunk[:, None, :] - train[None, :, :]  # (c, m, d)
            z = diff[..., rest] / h_now[rest]
            sq_rest = (z * z).sum(-1)  # (c, m)
            for t, h in enumerate(trials):
                zb = diff[..., a:b] / h[a:b]
                lp = -0.5 * (sq_rest + (zb * zb).sum(-1)) - const[t]
                scores[t] += float((torch.logsumexp(lp, dim=1) - log_m).sum())
    return scores / len(x)


def cross_validate(
    x: np.ndarray,
    rng: np.random.Generator,
    blocks: tuple[int, ...] | None = None,
    n_folds: int = 5,
    sweeps: int = 2,
) -> np.ndarray:
    """(d,) bandwidths for x (n, d): Silverman per dimension, scaled by n_folds-fold CV.

    ``blocks`` splits the columns into consecutive groups (e.g. (dS, dA)); each group gets
    one CV factor on Silverman's per-dimension widths, found by coordinate ascent over
    ``CV_FACTORS``. A factor per *column* collapses on grid or symmetric data (cos θ of a
    grid has exact twins ±θ, so one column's likelihood rewards h → 0 while the others stay
    wide). Rows that share the first block (the same state recorded with several actions)
    fall in the same fold, or each held-out point would have an exact twin in training.
    """
    n_all, d = x.shape
    blocks = blocks or (d,)
    shrink = 1.0
    if n_all > MAX_CV_POINTS:
        # CV on a subsample, then shrink at the KDE's optimal rate n^(-1/(d+4)) (Silverman's)
        # to the full size: the likelihood curve is smooth in h, a subsample pins it down.
        x = x[rng.choice(n_all, MAX_CV_POINTS, replace=False)]
        shrink = (MAX_CV_POINTS / n_all) ** (1.0 / (d + 4))
    n = len(x)
    base = floor_bandwidths(silverman(x), x)
    if n < 2 * n_folds:
        return floor_bandwidths(base * shrink, x)
    _, group = np.unique(x[:, : blocks[0]], axis=0, return_inverse=True)
    group = np.asarray(group).reshape(-1)
    if group.max() + 1 < n_folds:
        return floor_bandwidths(base * shrink, x)
    folds = rng.permutation(np.arange(group.max() + 1) % n_folds)[group]
    edges = np.cumsum((0, *blocks))
    factors = np.ones(d)
    for _ in range(sweeps):
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            scores = block_scores(x, base, factors, (a, b), folds)
            factors[a:b] = CV_FACTORS[int(np.argmax(scores))]
    # The search tunes h to the subsample; only then shrink it to the full n.
    return floor_bandwidths(base * factors * shrink, x)


def isotropic_actions(h_a: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """(dA,) action bandwidths with one shape relative to the action bounds: every dimension
    gets the widest dimension's fraction of its range.

    CV's per-dimension shape reflects how the *behaviour* varied; the gradient has to move
    the policy along every action dimension, and a dimension the demonstrations barely
    varied gets a kernel too narrow to do so (on the appendix-B LQR this alone took the
    gradient's cosine with the truth from ≈0.8 to ≥0.99). Unbounded actions keep CV's shape.
    """
    span = np.asarray(high, dtype=np.float64) - np.asarray(low, dtype=np.float64)
    if len(h_a) < 2 or not np.all(np.isfinite(span) & (span > 0)):
        return h_a
    return float(np.max(h_a / span)) * span


def effective_size(log_w: torch.Tensor) -> torch.Tensor:
    """ESS of each row of unnormalised log weights (m, K): (Σw)²/Σw², computed stably."""
    return torch.exp(2 * torch.logsumexp(log_w, dim=1) - torch.logsumexp(2 * log_w, dim=1))


def action_widening(
    log_psi: torch.Tensor,
    nbr_actions: torch.Tensor,
    h_a: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    rng: np.random.Generator,
    rho: float = 0.75,
    max_rows: int = 2000,
) -> np.ndarray:
    """(dA,) widening factors c_d ≥ 1 of the action bandwidths (module docstring, point 4).

    Each action dimension is widened on its own, with the other dimensions' kernels left
    out, so a dimension along which the demonstrations happened to vary little (and CV made
    narrow) still gets a kernel wide enough for the gradient to move the policy along it.

    log_psi: (m, K) state-kernel log weights of next states' candidates; nbr_actions:
    (m, K, dA) their actions; h_a: (dA,) cross-validated bandwidths; low/high: action bounds.
    """
    m = log_psi.shape[0]
    rows = torch.as_tensor(rng.choice(m, min(m, max_rows), replace=False))
    lp, na = log_psi[rows], nbr_actions[rows]
    target = rho * effective_size(lp)
    a = torch.as_tensor(rng.uniform(low, high, size=(len(rows), 1, len(h_a))), dtype=lp.dtype)
    out = np.ones(len(h_a))
    for d in range(len(h_a)):
        span = float((high[d] - low[d]) / h_a[d]) if np.isfinite(high[d] - low[d]) else 1e3
        grid = np.geomspace(1.0, max(span * 4, 1.0), 60)
        out[d] = grid[-1]
        for c in grid:
            h = torch.as_tensor([h_a[d] * c], dtype=lp.dtype)
            ess = effective_size(lp + log_gauss(a[..., d : d + 1] - na[..., d : d + 1], h))
            if float(torch.median(ess / target)) >= 1.0:
                out[d] = c
                break
    return out
