"""Gauss-Hermite rules: expectations under Gaussians by weighted nodes, for the slot priors' Gaussian
sums, the slots guide's visible fractions and the rSLDS slot dynamics' softmax expectations."""

from __future__ import annotations

import numpy as np


def gauss_hermite(points_per_axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Tensor Gauss-Hermite rule of a 2-D standard normal: nodes [n^2, 2], log weights [n^2]
    (normalised; exact for polynomials up to degree 2n - 1 in each coordinate)."""
    x, w = np.polynomial.hermite_e.hermegauss(points_per_axis)
    w = w / w.sum()
    gx, gy = np.meshgrid(x, x, indexing="ij")
    wx, wy = np.meshgrid(w, w, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel()], -1), np.log((wx * wy).ravel())
