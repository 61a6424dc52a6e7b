"""Pose uncertainty: the error convention of the predicted covariance, its propagation along
a trajectory, and how well it is calibrated (docs/CONVENTIONS.md "Pose uncertainty").

Convention (the same in Rust, rust/dap-runtime/src/pose.rs, `propagate_covariance`): the error of a
relative pose T = (R, t) of pair k is the right perturbation xi = (phi, rho) with
T_true = T Exp(xi) to first order, i.e.

    phi = log(R^T R_true)          rotation vector, radians, child-frame (camera k+1) axes
    rho = R^T (t_true - t)         metres, child-frame axes

in the order (rx, ry, rz, tx, ty, tz) of the pose itself. The decoder predicts its
log-variances per channel (decoder.covariance "diagonal"); the absolute pose's covariance
follows to first order: with T_(k+1) = T_k dT_k and independent pair errors,

    Sigma_(k+1) = Ad(dT_k^-1) Sigma_k Ad(dT_k^-1)^T + Sigma_pair_k,   Sigma_0 = 0,

Ad((R, t)) = [[R, 0], [t^ R, R]] in (phi, rho) order, and Sigma_k in camera k's axes.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from dap import geometry
from dap.metrics import save_figure

# The probability mass within 1 and 2 sigma of a normal variable (68.27 %, 95.45 %) and the
# 6-dof chi-square quantiles at them (7.04, 12.85): a calibrated 6-D Gaussian error falls
# inside its k-sigma region with the 1-D k-sigma probability.
SIGMA_PROBABILITY = {1: math.erf(1 / math.sqrt(2)), 2: math.erf(2 / math.sqrt(2))}


def chi2_6(probability: float) -> float:
    from scipy.stats import chi2

    return float(chi2.ppf(probability, 6))


def skew(v: np.ndarray) -> np.ndarray:
    """(3,) -> (3, 3) with skew(v) @ w = v x w."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def adjoint(pose: np.ndarray) -> np.ndarray:
    """(4, 4) pose -> (6, 6) adjoint in (phi, rho) order: T Exp(xi) T^-1 = Exp(Ad(T) xi)."""
    rot, t = pose[:3, :3], pose[:3, 3]
    out = np.zeros((6, 6))
    out[:3, :3] = rot
    out[3:, 3:] = rot
    out[3:, :3] = skew(t) @ rot
    return out


def pair_errors(relative: np.ndarray, true_relative: np.ndarray) -> np.ndarray:
    """(P, 4, 4) estimated and true relative poses -> (P, 6) errors xi (module doc)."""
    rot, t = relative[:, :3, :3], relative[:, :3, 3]
    phi = geometry.so3_log(np.einsum("pji,pjk->pik", rot, true_relative[:, :3, :3]))
    rho = np.einsum("pji,pj->pi", rot, true_relative[:, :3, 3] - t)
    return np.concatenate([phi, rho], axis=1)


def propagate(relative: np.ndarray, pair_covariance: np.ndarray) -> np.ndarray:
    """(P, 4, 4) relative poses, (P, 6, 6) their error covariances -> (P+1, 6, 6) the
    absolute poses' covariances (module doc; frame 0 exact)."""
    out = np.zeros((len(relative) + 1, 6, 6))
    for k, (step, cov) in enumerate(zip(relative, pair_covariance)):
        a = adjoint(geometry.invert_pose(step))
        out[k + 1] = a @ out[k] @ a.T + cov
    return out


def diagonal_covariance(log_var: np.ndarray) -> np.ndarray:
    """(P, 6) log-variances -> (P, 6, 6) diagonal covariances."""
    var = np.exp(np.asarray(log_var, dtype=np.float64))
    return np.einsum("pi,ij->pij", var, np.eye(6))


def sigmas(log_var: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P, 6) log-variances -> (P,) rotation and (P,) translation sigmas: the square roots
    of the channels' variance sums (rad, m)."""
    var = np.exp(np.asarray(log_var, dtype=np.float64))
    return np.sqrt(var[:, :3].sum(1)), np.sqrt(var[:, 3:].sum(1))


def calibration(errors: np.ndarray, log_var: np.ndarray) -> dict[str, float]:
    """How well predicted diagonal covariances describe actual errors (P, 6):
    the fractions of whitened squared errors inside the 6-dof chi-square 1- and 2-sigma
    regions (68.27 % / 95.45 % when calibrated), the Spearman rank correlation over pairs of
    the predicted translation sigma (sqrt of the translation variances' sum) and the
    translation error's norm, the same for rotation, and the mean Gaussian NLL."""
    e = np.asarray(errors, dtype=np.float64)
    s = np.asarray(log_var, dtype=np.float64)
    if e.shape != s.shape or e.ndim != 2 or e.shape[1] != 6:
        raise ValueError(f"errors {e.shape} and log_var {s.shape} must both be (P, 6)")
    keep = np.isfinite(e).all(1) & np.isfinite(s).all(1)
    e, s = e[keep], s[keep]
    if len(e) == 0:
        return {"pairs": 0}
    whitened = (e * e * np.exp(-s)).sum(1)
    sigma_r, sigma_t = sigmas(s)
    return {
        "pairs": int(len(e)),
        "coverage_1sigma": float(np.mean(whitened <= chi2_6(SIGMA_PROBABILITY[1]))),
        "coverage_2sigma": float(np.mean(whitened <= chi2_6(SIGMA_PROBABILITY[2]))),
        "spearman_t": spearman(sigma_t, np.linalg.norm(e[:, 3:], axis=1)),
        "spearman_r": spearman(sigma_r, np.linalg.norm(e[:, :3], axis=1)),
        "nll": float(np.mean(0.5 * (whitened + s.sum(1)) + 3.0 * math.log(2.0 * math.pi))),
    }


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation (scipy.stats.spearmanr); NaN when either side is constant."""
    from scipy.stats import spearmanr

    if len(a) < 2 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return float("nan")
    return float(spearmanr(a, b).statistic)


def outage_sigma(log_var: np.ndarray, gnss_valid: np.ndarray) -> dict[str, float]:
    """Median predicted translation sigma (m) on pairs with and without a GNSS fix."""
    _, sigma_t = sigmas(log_var)
    valid = np.asarray(gnss_valid, dtype=bool)[:len(sigma_t)]
    out = {"sigma_t_fix": float(np.median(sigma_t[valid])) if valid.any() else math.nan,
           "sigma_t_outage": float(np.median(sigma_t[~valid])) if (~valid).any() else math.nan}
    return out


def plot_uncertainty(path_png: str | Path, errors: np.ndarray, log_var: np.ndarray,
                     gnss_valid: np.ndarray | None = None, title: str = "") -> Path:
    """Translation error per pair and the predicted 1- and 2-sigma along the sequence
    (log scale), GNSS outages shaded; saved as PNG (Agg canvas, headless)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    err_t = np.linalg.norm(np.asarray(errors)[:, 3:], axis=1)
    _, sigma_t = sigmas(log_var)
    pairs = np.arange(len(err_t))
    fig = Figure(figsize=(11, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    if gnss_valid is not None:
        outage = ~np.asarray(gnss_valid, dtype=bool)[:len(err_t)]
        edges = np.flatnonzero(np.diff(np.concatenate([[0], outage.astype(int), [0]])))
        for k, (a, b) in enumerate(zip(edges[::2], edges[1::2])):
            ax.axvspan(a, b, color="orange", alpha=0.25, lw=0, label="GNSS outage" if k == 0 else None)
    ax.plot(pairs, err_t, ".", ms=2, color="k", alpha=0.5, label="|translation error| (m)")
    ax.plot(pairs, sigma_t, "b-", lw=1, label="predicted sigma (m)")
    ax.plot(pairs, 2 * sigma_t, "b:", lw=1, label="2 sigma")
    ax.set_yscale("log")
    ax.set_xlabel("pair")
    ax.set_ylabel("m")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    return save_figure(fig, ax, path_png, title)
