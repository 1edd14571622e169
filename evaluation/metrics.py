"""The paper's metrics of per-step Gaussian-mixture predictions
(:class:`~navsds.models.trajectory_mixture.TrajectoryMixture`): displacement errors (ADE, FDE,
minADE_k / minFDE_k), NCE, NLL, HDR coverage and calibration, each [A, H] per agent and step
(definitions: :doc:`/evaluation`). Pure ``jnp`` cores that run under ``jit``; outside a trace every
public function first checks its input and raises ``ValueError`` naming the argument."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from navsds.models.trajectory_mixture import TrajectoryMixture, mixture_log_prob
from navsds.numerics import flat_random
from navsds.numerics.constants import LOG_2PI
from navsds.numerics.tracing import is_concrete

#: Largest allowed ``|Σ_k w_k - 1|`` (float32 sums of 10 weights stay well inside it).
WEIGHT_TOLERANCE = 1e-4

#: Default levels of :func:`coverage` (and of the coverage keys of :func:`evaluate`).
COVERAGE_LEVELS = (0.5, 0.9, 0.95)

#: Default levels of :func:`calibration_curve`: 0.05, 0.10, ..., 0.95.
CALIBRATION_LEVELS = tuple(round(0.05 * i, 2) for i in range(1, 20))

#: Draws x components evaluated at once by the Monte Carlo HDR estimator when ``chunk_size`` is None
#: (bounds its working memory; bench/README.md has the sizes).
HDR_ELEMENTS = 2**22


class MetricReport(NamedTuple):
    """What :func:`evaluate` returns.

    Attributes:
        overall: "ADE", "FDE", "NCE" (metres), "NLL" (nats), "coverage50", "coverage90",
            "coverage95" (fractions), and "minADE_k" / "minFDE_k" (metres) for each k when samples are given.
        per_step: [H] numpy arrays "ADE", "NCE", "NLL", "coverage90", averaged over the agents valid at
            each step (NaN at a step where no agent is valid: there is nothing to average, and NaN
            cannot be mistaken for a score).
        count: [H] the number of valid agents per step.
    """

    overall: dict[str, float]
    per_step: dict[str, np.ndarray]
    count: np.ndarray


# --- input checks --------------------------------------------------------------------------------


def _first_bad(bad: np.ndarray) -> tuple[int, ...]:
    return tuple(int(i) for i in np.argwhere(bad)[0])


def check_prediction(mixture: TrajectoryMixture, truth: jax.Array, mask: jax.Array | None = None) -> None:
    """Host-side checks of a mixture, the true positions and a mask (no-op on traced values).

    Only the agent-steps the mask keeps are checked for values: padded steps may hold anything.

    Raises:
        ValueError: naming the argument — shapes that do not fit together, non-finite values, negative
            weights or weights not summing to 1 (within :data:`WEIGHT_TOLERANCE`), covariances that are not
            symmetric positive definite.
    """
    weights, means, covs = (jnp.shape(x) for x in mixture)
    if len(weights) < 1:
        raise ValueError(f"mixture.weights must be [..., K], got shape {weights}")
    lead, k = weights[:-1], weights[-1]
    if k < 1:
        raise ValueError("mixture has no components (K = 0)")
    if means != (*lead, k, 2):
        raise ValueError(f"mixture.means must be {(*lead, k, 2)} (weights {weights}), got {means}")
    if covs != (*lead, k, 2, 2):
        raise ValueError(f"mixture.covariances must be {(*lead, k, 2, 2)} (weights {weights}), got {covs}")
    if jnp.shape(truth) != (*lead, 2):
        raise ValueError(f"truth must be {(*lead, 2)} to match the mixture, got {jnp.shape(truth)}")
    if mask is not None and jnp.shape(mask) != lead:
        raise ValueError(f"mask must be {lead} to match the mixture, got {jnp.shape(mask)}")
    if not is_concrete(mixture, truth, mask):
        return
    valid = np.ones(lead, bool) if mask is None else np.asarray(mask, bool)
    y = np.asarray(truth)
    bad = valid & ~np.all(np.isfinite(y), axis=-1)
    if bad.any():
        raise ValueError(f"truth has a non-finite value at {_first_bad(bad)} (mask that step or clean it)")
    w, mu, cov = (np.asarray(x) for x in mixture)
    for name, x in (("weights", w), ("means", mu), ("covariances", cov)):
        bad = valid & ~np.all(np.isfinite(x.reshape(*lead, -1)), axis=-1)
        if bad.any():
            raise ValueError(f"mixture.{name} has a non-finite value at {_first_bad(bad)}")
    bad = valid & (np.any(w < 0, axis=-1) | (np.abs(np.sum(w, axis=-1) - 1.0) > WEIGHT_TOLERANCE))
    if bad.any():
        i = _first_bad(bad)
        raise ValueError(f"mixture.weights at {i} must be non-negative and sum to 1, got {w[i].tolist()}")
    a, b, c, d = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 0], cov[..., 1, 1]
    scale = np.abs(a) + np.abs(d)
    asym = np.abs(b - c) > 1e-6 * scale
    not_pd = ~((a > 0) & (a * d - b * c > 0))
    bad = valid & np.any(asym | not_pd, axis=-1)
    if bad.any():
        i = _first_bad(bad)
        raise ValueError(f"mixture.covariances at {i} are not all symmetric positive definite: {cov[i].tolist()}")


def _check_levels(levels: Sequence[float] | jax.Array, name: str = "levels") -> np.ndarray:
    arr = np.atleast_1d(np.asarray(levels, float))
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-D sequence, got shape {arr.shape}")
    if not np.all((arr > 0) & (arr < 1)):
        raise ValueError(f"{name} must lie in the open interval (0, 1), got {arr.tolist()}")
    return arr


def _valid_mask(mask: jax.Array | None, lead: tuple[int, ...]) -> np.ndarray:
    valid = np.ones(lead, bool) if mask is None else np.asarray(mask, bool)
    if not valid.any():
        raise ValueError("mask removes every agent-step: there is nothing to evaluate")
    return valid


@jax.jit
def _sanitise(mixture: TrajectoryMixture, truth: jax.Array, valid: jax.Array) -> tuple[TrajectoryMixture, jax.Array]:
    """Padded (masked) entries replaced by a harmless standard Gaussian at the origin, so whatever they
    held (NaN, zeros) cannot reach the cores; the masked results are dropped afterwards."""
    v = valid
    k = jnp.shape(mixture.weights)[-1]
    dtype = jnp.result_type(mixture.means.dtype, jnp.asarray(truth).dtype)
    weights = jnp.where(v[..., None], mixture.weights, 1.0 / k).astype(dtype)
    means = jnp.where(v[..., None, None], mixture.means, 0.0).astype(dtype)
    covs = jnp.where(v[..., None, None, None], mixture.covariances, jnp.eye(2, dtype=dtype)).astype(dtype)
    return TrajectoryMixture(weights, means, covs), jnp.where(v[..., None], truth, 0.0).astype(dtype)


# --- per-step cores --------------------------------------------------------------------------------


def _component_distances(mixture: TrajectoryMixture, truth: jax.Array) -> jax.Array:
    """[..., K] ||μ_k - y|| (metres)."""
    return jnp.sqrt(jnp.sum((mixture.means - truth[..., None, :]) ** 2, axis=-1))


# The cores are jitted: one compilation per shape instead of an op-by-op dispatch (numpyro's
# MultivariateNormal alone is dozens of small compilations the first time).


@jax.jit
def _displacement(mixture: TrajectoryMixture, truth: jax.Array) -> jax.Array:
    return jnp.sum(mixture.weights * _component_distances(mixture, truth), axis=-1)


@jax.jit
def _nce(mixture: TrajectoryMixture, truth: jax.Array) -> jax.Array:
    spread = jnp.sqrt(jnp.trace(mixture.covariances, axis1=-2, axis2=-1))  # [..., K] RMS radius
    return jnp.sum(mixture.weights * jnp.abs(_component_distances(mixture, truth) - spread), axis=-1)


@jax.jit
def _nll(mixture: TrajectoryMixture, truth: jax.Array) -> jax.Array:
    return -mixture_log_prob(mixture, truth)


def displacement_error(mixture: TrajectoryMixture, truth: jax.Array) -> jax.Array:
    """[A, H] mixture-weighted Euclidean error ``Σ_k w_k ||μ_k - y||`` (metres).

    The paper's ADE is its mean over steps and agents, FDE its value at the final step."""
    check_prediction(mixture, truth)
    return _displacement(mixture, truth)


def normalized_calibration_error(mixture: TrajectoryMixture, truth: jax.Array) -> jax.Array:
    """[A, H] the paper's NCE (metres): per component, the absolute gap between its displacement error
    and its predicted standard error, averaged with the mixing weights:

        NCE = Σ_k w_k | ||μ_k - y|| - sqrt(tr Σ_k) |

    The predicted standard error of component k is taken as ``s_k = sqrt(tr Σ_k)``, the component's
    RMS radial error: for ``X ~ N(μ_k, Σ_k)``, ``E ||X - μ_k||² = tr Σ_k`` exactly, for any covariance
    shape, in the same units (metres) as the displacement. A component whose error matches its
    claimed spread scores low; an over-confident one (small ``Σ_k``, large error) or an under-confident
    one (large ``Σ_k``, small error) scores high. NCE is a per-sample gap, so it is not 0 even for a
    perfectly calibrated prediction: for an isotropic component ``Σ = σ² I`` with ``y`` drawn from it,
    ``||X - μ||`` is Rayleigh(σ) and ``E NCE = E |R - √2 σ| ≈ 0.555 σ`` — lower for sharper calibrated
    predictions, as a calibration-and-sharpness score should be.
    """
    check_prediction(mixture, truth)
    return _nce(mixture, truth)


def negative_log_likelihood(mixture: TrajectoryMixture, truth: jax.Array) -> jax.Array:
    """[A, H] ``-log p(y)`` under each step's mixture (nats;
    :func:`~navsds.models.trajectory_mixture.mixture_log_prob`)."""
    check_prediction(mixture, truth)
    return _nll(mixture, truth)


# --- highest-density regions ---------------------------------------------------------------------


def _exact_mass(mixture: TrajectoryMixture, truth: jax.Array) -> jax.Array:
    """K = 1: the mass of the Gaussian's HDR whose boundary passes through y, ``1 - exp(-r² / 2)``
    with ``r²`` the squared Mahalanobis distance (the chi-square(2) CDF)."""
    dx, dy = jnp.moveaxis(truth - mixture.means[..., 0, :], -1, 0)
    cov = mixture.covariances[..., 0, :, :]
    a, b, d = cov[..., 0, 0], 0.5 * (cov[..., 0, 1] + cov[..., 1, 0]), cov[..., 1, 1]
    r2 = (d * dx**2 - 2.0 * b * dx * dy + a * dy**2) / (a * d - b**2)  # the 2 x 2 inverse in closed form
    return -jnp.expm1(-0.5 * r2)


def _planar_log_density(weights: jax.Array, means: jax.Array, covs: jax.Array, x: jax.Array) -> jax.Array:
    """[N] log density of points ``x`` [N, 2] under one step's mixture (weights [K], means [K, 2],
    covariances [K, 2, 2]): :func:`~navsds.models.trajectory_mixture.mixture_log_prob` with the 2 x 2 inverse
    and determinant in closed form: the Monte Carlo HDR estimator evaluates it at num_draws x K points
    per agent-step, where numpyro's batched Cholesky solves cost several times the run and compile
    time on CPU (bench/README.md); the tests hold the two equal."""
    a, b, d = covs[..., 0, 0], 0.5 * (covs[..., 0, 1] + covs[..., 1, 0]), covs[..., 1, 1]
    det = a * d - b * b
    diff = x[:, None, :] - means  # [N, K, 2]
    dx, dy = diff[..., 0], diff[..., 1]
    maha = (d * dx**2 - 2.0 * b * dx * dy + a * dy**2) / det
    log_comp = jnp.log(weights) - LOG_2PI - 0.5 * jnp.log(det) - 0.5 * maha
    return jax.nn.logsumexp(log_comp, axis=-1)


def _mc_mass(key: jax.Array, weights: jax.Array, means: jax.Array, covs: jax.Array, y: jax.Array, num_draws: int):
    """One step's Monte Carlo HDR mass: the fraction of ``num_draws`` draws from the mixture whose
    density is at least the density at y."""
    k_comp, k_noise = jax.random.split(key)
    # components by inverse CDF (one uniform per draw; a Gumbel draw per component costs K times more)
    cdf = jnp.cumsum(weights)
    u = jax.random.uniform(k_comp, (num_draws,), means.dtype) * cdf[-1]
    comp = jnp.minimum(jnp.sum(u[:, None] >= cdf[None, :], axis=1), weights.shape[0] - 1)
    z = flat_random.normal(k_noise, (num_draws, 2), means.dtype)
    # x = μ + L z with L the 2 x 2 Cholesky factor in closed form
    c = covs[comp]
    l00 = jnp.sqrt(c[:, 0, 0])
    l10 = c[:, 1, 0] / l00
    l11 = jnp.sqrt(c[:, 1, 1] - l10**2)
    draws = means[comp] + jnp.stack([l00 * z[:, 0], l10 * z[:, 0] + l11 * z[:, 1]], axis=-1)
    log_p_draws = _planar_log_density(weights, means, covs, draws)  # [num_draws]
    log_p_y = _planar_log_density(weights, means, covs, y[None])[0]
    return jnp.mean(log_p_draws >= log_p_y)


@partial(jax.jit, static_argnames=("num_draws", "chunk_size"))
def _hdr_mass(
    mixture: TrajectoryMixture, truth: jax.Array, rng_key: jax.Array, num_draws: int, chunk_size: int | None
) -> jax.Array:
    lead = jnp.shape(truth)[:-1]
    k = jnp.shape(mixture.weights)[-1]
    if k == 1:
        return _exact_mass(mixture, truth)
    n = int(np.prod(lead))
    chunk = min(n, max(1, HDR_ELEMENTS // (num_draws * k)) if chunk_size is None else chunk_size)
    num_chunks = -(-n // chunk)
    keys = jax.random.split(rng_key, n)  # one key per agent-step: the draws do not depend on the chunking
    flat = (
        keys,
        mixture.weights.reshape(n, k),
        mixture.means.reshape(n, k, 2),
        mixture.covariances.reshape(n, k, 2, 2),
        truth.reshape(n, 2),
    )

    def chunked(x):  # padded to whole chunks (repeating entry 0), so one chunk body is compiled, not two
        x = jnp.concatenate([x, jnp.repeat(x[:1], num_chunks * chunk - n, axis=0)])
        return x.reshape(num_chunks, chunk, *x.shape[1:])

    padded = jax.tree_util.tree_map(chunked, flat)
    mass = jax.lax.map(jax.vmap(lambda args: _mc_mass(*args, num_draws)), padded)
    return mass.reshape(-1)[:n].reshape(lead)


def hdr_mass(
    mixture: TrajectoryMixture,
    truth: jax.Array,
    rng_key: jax.Array | None = None,
    num_draws: int = 2000,
    chunk_size: int | None = None,
) -> jax.Array:
    """[A, H] in [0, 1]: the probability mass of the smallest highest-density region (HDR) of the
    step's mixture that contains the truth, ``u = P(p(X) >= p(y))`` for ``X`` from the mixture.

    The truth lies in the HDR holding probability ``level`` exactly when ``u <= level``
    (:func:`in_region`), so for a calibrated predictor ``u`` is uniform on [0, 1] and its empirical CDF
    is the calibration curve.

    Estimator. K = 1 (static shape): exact, ``u = 1 - exp(-r² / 2)`` with ``r² = (y - μ)^T Σ^-1 (y - μ)``
    (the chi-square(2) CDF; the HDR of a Gaussian is the ellipse ``r² <= -2 log(1 - level)``).
    K > 1: Monte Carlo from the mixture itself (Hyndman's HDR estimator): draw ``x_1..x_n`` from the
    mixture (n = ``num_draws``, fresh draws per agent-step), and ``u = (1/n) #{i : p(x_i) >= p(y)}``.
    This is the density-quantile rule: ``u <= level`` exactly when ``p(y)`` exceeds the
    ``(floor(n level) + 1)``-th largest of the ``p(x_i)``, the empirical (1 - level) quantile of the
    draws' densities. Its standard error is about ``sqrt(level (1 - level) / n)`` in the mass (0.007 at
    level 0.9 and n = 2000), and the draws are independent across agent-steps, so averaged coverage is
    nearly unaffected.

    Args:
        rng_key: seeds the draws (unused for K = 1); None uses ``jax.random.key(0)``.
        chunk_size: agent-steps evaluated at once (default: :data:`HDR_ELEMENTS` / (num_draws K)).
    """
    check_prediction(mixture, truth)
    if num_draws < 1:
        raise ValueError(f"num_draws must be >= 1, got {num_draws}")
    key = jax.random.key(0) if rng_key is None else rng_key
    return _hdr_mass(mixture, truth, key, num_draws, chunk_size)


def in_region(
    mixture: TrajectoryMixture,
    truth: jax.Array,
    level: float,
    rng_key: jax.Array | None = None,
    num_draws: int = 2000,
    chunk_size: int | None = None,
) -> jax.Array:
    """[A, H] bool: the truth lies in the highest-density region of the step's mixture holding
    probability ``level`` (``hdr_mass(...) <= level``; exact for K = 1: ``r² <= -2 log(1 - level)``,
    Monte Carlo from the mixture for K > 1 — see :func:`hdr_mass`)."""
    if is_concrete(level):
        _check_levels(level, "level")
    return hdr_mass(mixture, truth, rng_key, num_draws, chunk_size) <= level


def _masked_frequencies(mass: np.ndarray, valid: np.ndarray, levels: np.ndarray) -> np.ndarray:
    inside = mass[valid][None, :] <= levels[:, None]
    return inside.mean(axis=1)


def coverage(
    mixture: TrajectoryMixture,
    truth: jax.Array,
    levels: Sequence[float] = COVERAGE_LEVELS,
    rng_key: jax.Array | None = None,
    mask: jax.Array | None = None,
    num_draws: int = 2000,
) -> dict[float, float]:
    """Empirical HDR coverage per level: the fraction of valid agent-steps whose truth lies in the
    step's ``level`` HDR (:func:`in_region`; one set of Monte Carlo draws serves every level).

    Args:
        mask: [A, H] bool, the agent-steps to count (default all); masked entries may hold anything.
        rng_key: None uses ``jax.random.key(0)``.
    """
    lv = _check_levels(levels)
    check_prediction(mixture, truth, mask)
    valid = _valid_mask(mask, jnp.shape(truth)[:-1])
    mix, y = _sanitise(mixture, truth, jnp.asarray(valid))
    key = jax.random.key(0) if rng_key is None else rng_key
    mass = np.asarray(_hdr_mass(mix, y, key, num_draws, None))
    return {float(level): float(f) for level, f in zip(lv, _masked_frequencies(mass, valid, lv), strict=True)}


def calibration_curve(
    mixture: TrajectoryMixture,
    truth: jax.Array,
    rng_key: jax.Array | None = None,
    levels: Sequence[float] = CALIBRATION_LEVELS,
    mask: jax.Array | None = None,
    num_draws: int = 2000,
) -> tuple[np.ndarray, np.ndarray]:
    """(levels [L], empirical coverage [L]): the reliability curve of the HDRs; a calibrated predictor
    lies on the diagonal. See :func:`coverage`."""
    lv = _check_levels(levels)
    cov = coverage(mixture, truth, lv, rng_key, mask, num_draws)
    return lv, np.array([cov[float(level)] for level in lv])


# --- sampled futures -----------------------------------------------------------------------------


def _last_valid(valid: jax.Array) -> jax.Array:
    """[A] index of each agent's last valid step (0 for an agent with none)."""
    h = valid.shape[-1]
    return h - 1 - jnp.argmax(valid[..., ::-1], axis=-1)


@partial(jax.jit, static_argnames=("k",))
def _min_displacement(samples: jax.Array, truth: jax.Array, k: int, valid: jax.Array) -> tuple[jax.Array, jax.Array]:
    d = jnp.sqrt(jnp.sum((samples[:, :k] - truth[:, None]) ** 2, axis=-1))  # [A, k, H]
    v = valid[:, None, :]
    d = jnp.where(v, d, 0.0)
    count = jnp.sum(valid, axis=-1)  # [A]
    ade = jnp.sum(d, axis=-1) / jnp.maximum(count, 1)[:, None]  # [A, k]
    last = _last_valid(valid)
    fde = jnp.take_along_axis(d, last[:, None, None], axis=-1)[..., 0]  # [A, k]
    none = count == 0
    return jnp.where(none, jnp.nan, jnp.min(ade, axis=1)), jnp.where(none, jnp.nan, jnp.min(fde, axis=1))


def min_displacement(
    samples: jax.Array, truth: jax.Array, k: int, mask: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """(minADE_k [A], minFDE_k [A]) over the first ``k`` sampled futures (metres).

    minADE_k is the smallest, over the k samples, of the sample's mean Euclidean error over the steps;
    minFDE_k the smallest error at the final step — each minimised on its own, so the two may pick
    different samples. With a ``mask`` [A, H] the mean runs over each agent's valid steps and the
    final step is its last valid step; an agent with no valid step gets NaN.

    Args:
        samples: [A, S, H, 2] sampled futures; the first k are used (samples are exchangeable draws).
        truth: [A, H, 2].
        k: 1 <= k <= S.
    """
    s_shape, t_shape = jnp.shape(samples), jnp.shape(truth)
    if len(s_shape) != 4 or s_shape[-1] != 2:
        raise ValueError(f"samples must be [agents, samples, steps, 2], got shape {s_shape}")
    a, s, h, _ = s_shape
    if t_shape != (a, h, 2):
        raise ValueError(f"truth must be {(a, h, 2)} to match samples {s_shape}, got {t_shape}")
    if not 1 <= k <= s:
        raise ValueError(f"k must be in [1, {s}] (the number of samples), got {k}")
    if mask is not None and jnp.shape(mask) != (a, h):
        raise ValueError(f"mask must be {(a, h)}, got {jnp.shape(mask)}")
    valid = jnp.ones((a, h), bool) if mask is None else jnp.asarray(mask, bool)
    if is_concrete(samples, truth, mask):
        v = np.asarray(valid)
        bad = v & ~np.all(np.isfinite(np.asarray(truth)), axis=-1)
        if bad.any():
            raise ValueError(f"truth has a non-finite value at {_first_bad(bad)}")
        bad = v & ~np.all(np.isfinite(np.asarray(samples)[:, :k]), axis=(1, 3))
        if bad.any():
            raise ValueError(f"samples has a non-finite value at agent, step {_first_bad(bad)}")
    samples = jnp.where(valid[:, None, :, None], samples, 0.0)
    truth = jnp.where(valid[..., None], truth, 0.0)
    return _min_displacement(samples, truth, k, valid)


# --- the report ----------------------------------------------------------------------------------


def _per_step_mean(x: np.ndarray, valid: np.ndarray, count: np.ndarray) -> np.ndarray:
    total = np.where(valid, x, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def evaluate(
    mixture: TrajectoryMixture,
    truth: jax.Array,
    rng_key: jax.Array,
    mask: jax.Array | None = None,
    samples: jax.Array | None = None,
    ks: Sequence[int] = (1, 5, 20),
    num_draws: int = 2000,
) -> MetricReport:
    """All metrics of a prediction, overall and per step, over the valid agent-steps only.

    Masked (invalid) agent-steps are excluded from every average; what they hold is never read (they may
    be NaN). Overall: "ADE", "NCE", "NLL" and "coverage50/90/95" are means over the valid agent-steps;
    "FDE" is the mean, over agents with a valid step, of the displacement error at each agent's last
    valid step (the final step for complete data, so padding the horizon does not change it); with
    ``samples``, "minADE_k" / "minFDE_k" (:func:`min_displacement`, same conventions) are means over
    those agents. Per step (:class:`MetricReport`): means over the agents valid at the step, NaN (with a
    warning) where none is.

    Args:
        mixture: leading [A, H].
        truth: [A, H, 2].
        rng_key: seeds the Monte Carlo HDR estimator (K > 1; :func:`hdr_mass`).
        mask: [A, H] bool, valid agent-steps (default all).
        samples: [A, S, H, 2] sampled futures, for minADE_k / minFDE_k.
        ks: the k of minADE_k / minFDE_k (each <= S).

    Raises:
        ValueError: bad input (see :func:`check_prediction`), or a mask that removes every agent-step.
    """
    if jnp.ndim(mixture.weights) != 3:
        raise ValueError(f"mixture.weights must be [agents, steps, K], got shape {jnp.shape(mixture.weights)}")
    check_prediction(mixture, truth, mask)
    lead = jnp.shape(truth)[:-1]
    valid = _valid_mask(mask, lead)
    if samples is not None:
        s_shape = jnp.shape(samples)
        if len(s_shape) != 4 or (s_shape[0], s_shape[2], s_shape[3]) != (lead[0], lead[1], 2):
            raise ValueError(f"samples must be [{lead[0]}, S, {lead[1]}, 2] to match truth, got {s_shape}")
        for k in ks:
            if not 1 <= k <= s_shape[1]:
                raise ValueError(f"ks: k = {k} is outside [1, {s_shape[1]}] (the number of samples)")
    mix, y = _sanitise(mixture, truth, jnp.asarray(valid))
    de = np.asarray(_displacement(mix, y))
    nce = np.asarray(_nce(mix, y))
    nll = np.asarray(_nll(mix, y))
    mass = np.asarray(_hdr_mass(mix, y, rng_key, num_draws, None))

    count = valid.sum(axis=0)
    if (count == 0).any():
        warnings.warn(
            f"steps {np.flatnonzero(count == 0).tolist()} have no valid agent: their per-step metrics are NaN",
            RuntimeWarning,
            stacklevel=2,
        )
    has_any = valid.any(axis=1)
    last = np.asarray(_last_valid(jnp.asarray(valid)))
    fde = de[np.arange(lead[0]), last][has_any]
    overall = {
        "ADE": float(de[valid].mean()),
        "FDE": float(fde.mean()),
        "NCE": float(nce[valid].mean()),
        "NLL": float(nll[valid].mean()),
    }
    for level in COVERAGE_LEVELS:
        overall[f"coverage{round(level * 100)}"] = float(np.mean(mass[valid] <= level))
    if samples is not None:
        for k in ks:
            min_ade, min_fde = (np.asarray(x) for x in min_displacement(samples, truth, k, valid))
            overall[f"minADE_{k}"] = float(min_ade[has_any].mean())
            overall[f"minFDE_{k}"] = float(min_fde[has_any].mean())
    per_step = {
        "ADE": _per_step_mean(de, valid, count),
        "NCE": _per_step_mean(nce, valid, count),
        "NLL": _per_step_mean(nll, valid, count),
        "coverage90": _per_step_mean((mass <= 0.9).astype(float), valid, count),
    }
    return MetricReport(overall=overall, per_step=per_step, count=count)
