"""Sampled futures -> per-step Gaussian-mixture summary (the paper's predictive protocol): at every
future step, a K-component full-covariance mixture fitted by MAP-EM to an agent's S sampled
positions, under a weak prior scaled to that step's sample cloud with a floor of ``min_std`` metres,
so the sampled rSLDS is scored like the mixture models. The prior, the floor and the chunking are
set out in :doc:`/evaluation` ("From samples to mixtures")."""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from navsds.inference.guides.gmm import GMMGuide
from navsds.models.mixtures import GMM, GMMPrior, empirical_prior
from navsds.models.trajectory_mixture import TrajectoryMixture
from navsds.numerics.constants import LOG_2PI
from navsds.numerics.tracing import is_concrete

#: Default covariance floor of the summaries, in metres (standard deviation): 1 cm.
MIN_STD = 0.01

#: Prior mean of a component covariance, as a fraction of the step's sample covariance (plus the floor).
COVARIANCE_FRACTION = 0.01

#: Elements (agents x steps x samples x components) fitted at once when ``chunk_size`` is None: it
#: bounds the working memory of a call (XLA's memory analysis: tens of bytes per element in float64),
#: and larger chunks run no faster on CPU (bench/README.md).
CHUNK_ELEMENTS = 2_500_000


def cloud_prior(
    points: jax.Array, num_components: int, min_std: float = MIN_STD, prior_counts: float = 1.0
) -> GMMPrior:
    """The weak, data-scaled prior of one step's fit to ``points`` [S, 2] (metres): component means
    around the cloud mean (``kappa`` 1e-2), covariances Wishart worth ``prior_counts`` observations
    with prior mean :data:`COVARIANCE_FRACTION` times the cloud's covariance plus ``min_std² I``,
    Dirichlet(1) weights (:doc:`/evaluation`)."""
    prior = empirical_prior(
        points, num_components, "full", pseudo_counts=prior_counts, covariance_fraction=COVARIANCE_FRACTION
    )
    floor = prior_counts * min_std**2 * jnp.eye(points.shape[-1], dtype=points.dtype)
    return prior._replace(scale_inv=prior.scale_inv + floor)


def _planar_em(
    x: jax.Array, log_resp: jax.Array, prior: GMMPrior, num_iters: int
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``num_iters`` sweeps of :class:`~navsds.inference.guides.gmm.GMMGuide`'s MAP-EM (M-step at the
    joint Normal-Wishart mode, then responsibilities) for 2-D points ``x`` [S, 2] from responsibilities
    ``log_resp`` [S, K]; returns the last M-step's (weights [K], means [K, 2], covariances [K, 2, 2]).

    The same updates as the guide (a test holds them equal to 1e-10), written with the 2 x 2 algebra
    spelled out elementwise: vmapped over tens of thousands of clouds, the guide's general-D Cholesky
    factors and triangular solves of 2 x 2 blocks cost several times the whole sweep on CPU."""
    k = log_resp.shape[1]
    a0, m0, kappa0, dof0, w0 = prior.concentration, prior.mean, prior.kappa, prior.dof, prior.scale_inv
    px, py = x[:, 0:1], x[:, 1:2]  # [S, 1]

    def m_step(log_resp):
        r = jnp.exp(log_resp)  # [S, K]
        n = jnp.sum(r, 0)
        sx, sy = jnp.sum(r * px, 0), jnp.sum(r * py, 0)
        safe = jnp.maximum(n, jnp.finfo(x.dtype).tiny)
        xbar, ybar = sx / safe, sy / safe
        dx, dy = px - xbar, py - ybar  # [S, K]
        kappa = kappa0 + n
        shrink = kappa0 * n / kappa
        ex, ey = xbar - m0[0], ybar - m0[1]
        scale = 1.0 / (dof0 + n - 2.0)  # the joint mode: Σ = W^-1 / (ν - D)
        caa = (w0[0, 0] + jnp.sum(r * dx * dx, 0) + shrink * ex * ex) * scale
        cab = (w0[0, 1] + jnp.sum(r * dx * dy, 0) + shrink * ex * ey) * scale
        cbb = (w0[1, 1] + jnp.sum(r * dy * dy, 0) + shrink * ey * ey) * scale
        mx, my = (kappa0 * m0[0] + sx) / kappa, (kappa0 * m0[1] + sy) / kappa
        conc = a0 + n
        log_w = jnp.log(jnp.maximum(conc - 1.0, 0.0)) - jnp.log(jnp.sum(conc) - k)
        return log_w, mx, my, caa, cab, cbb

    def e_step(params):
        log_w, mx, my, caa, cab, cbb = params
        det = caa * cbb - cab**2
        dx, dy = px - mx, py - my
        maha = (cbb * dx * dx - 2.0 * cab * dx * dy + caa * dy * dy) / det
        log_rho = log_w - LOG_2PI - 0.5 * jnp.log(det) - 0.5 * maha
        return log_rho - jax.nn.logsumexp(log_rho, axis=1, keepdims=True)

    def sweep(_, carry):
        _, log_resp = carry
        params = m_step(log_resp)
        return params, e_step(params)

    params = m_step(log_resp)
    params, _ = jax.lax.fori_loop(0, num_iters - 1, sweep, (params, e_step(params)))
    log_w, mx, my, caa, cab, cbb = params
    covs = jnp.stack([jnp.stack([caa, cab], -1), jnp.stack([cab, cbb], -1)], -2)
    return jnp.exp(log_w), jnp.stack([mx, my], -1), covs


def _fit_cloud(
    key: jax.Array, points: jax.Array, num_components: int, num_iters: int, min_std: float, prior_counts: float
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """MAP-EM of a K-component mixture to ``points`` [S, 2]: (weights [K], means [K, 2], covariances
    [K, 2, 2]). The guide's k-means++ / Lloyd start, then ``_planar_em``."""
    centre = jnp.mean(points, axis=0)
    x = points - centre
    prior = cloud_prior(x, num_components, min_std, prior_counts)
    guide = GMMGuide(GMM(prior, "full"), point_estimate=True)
    state = guide.init(key, x)
    if num_iters == 0:
        params = guide.mixture_params(state)
        weights, means, covs = jnp.exp(params.log_weights), params.means, params.covariances
    else:
        weights, means, covs = _planar_em(x, state.log_resp, prior, num_iters)
    eye = jnp.eye(2, dtype=points.dtype)
    return weights, means + centre, covs + min_std**2 * eye


def default_chunk_size(num_steps: int, num_samples: int, num_components: int) -> int:
    """Agents per chunk for :data:`CHUNK_ELEMENTS` (at least 1)."""
    return max(1, CHUNK_ELEMENTS // max(1, num_steps * num_samples * num_components))


@partial(jax.jit, static_argnames=("num_components", "num_iters", "chunk_size", "min_std", "prior_counts"))
def _summarise(
    samples: jax.Array,
    rng_key: jax.Array,
    num_components: int,
    num_iters: int,
    chunk_size: int,
    min_std: float,
    prior_counts: float,
) -> TrajectoryMixture:
    a, _, h, _ = samples.shape
    # one key per (agent, step), fixed by rng_key and the shape alone: the result does not depend on the chunking
    keys = jax.random.split(rng_key, a * h).reshape(a, h, *jax.random.split(rng_key, 1).shape[1:])
    fit_steps = jax.vmap(
        partial(
            _fit_cloud, num_components=num_components, num_iters=num_iters, min_std=min_std, prior_counts=prior_counts
        )
    )

    def per_agent(args):
        agent_keys, agent_samples = args  # [H], [S, H, 2]
        return fit_steps(agent_keys, jnp.swapaxes(agent_samples, 0, 1))

    weights, means, covs = jax.lax.map(per_agent, (keys, samples), batch_size=min(chunk_size, a))
    return TrajectoryMixture(weights=weights, means=means, covariances=covs)


def _check_samples(samples: jax.Array, name: str = "samples") -> None:
    if samples.ndim != 4 or samples.shape[-1] != 2:
        raise ValueError(f"{name} must be [agents, samples, steps, 2], got shape {tuple(samples.shape)}")
    if 0 in samples.shape:
        raise ValueError(f"{name} is empty: shape {tuple(samples.shape)}")
    if is_concrete(samples):
        bad = ~np.isfinite(np.asarray(samples))
        if bad.any():
            agent, sample, step, _ = np.argwhere(bad)[0]
            raise ValueError(f"{name} has a non-finite value (agent {agent}, sample {sample}, step {step})")


def summarise_samples(
    samples: jax.Array,
    rng_key: jax.Array,
    num_components: int = 10,
    num_iters: int = 50,
    chunk_size: int | None = None,
    min_std: float = MIN_STD,
    prior_counts: float = 1.0,
) -> TrajectoryMixture:
    """Per (agent, step), a K-component full-covariance Gaussian mixture fitted to the sampled positions.

    MAP-EM of :class:`~navsds.inference.guides.gmm.GMMGuide` under the weak prior of the module
    docstring, from a k-means++ start; every returned covariance is at least ``min_std² I``.

    Args:
        samples: [A, S, H, 2] sampled futures, metres (A agents, S samples, H steps).
        rng_key: seeds the k-means++ starts; the result is a deterministic function of the key, the
            input and the settings (not of ``chunk_size``).
        num_components: K (at most S).
        num_iters: EM sweeps after the k-means start.
        chunk_size: agents fitted at once (all their steps vmapped); None picks
            :func:`default_chunk_size` (:data:`CHUNK_ELEMENTS` elements at once).
        min_std: covariance floor, metres (added to every returned covariance as ``min_std² I``).
        prior_counts: pseudo-observations of the covariance prior.

    Returns:
        TrajectoryMixture with weights [A, H, K], means [A, H, K, 2] and covariances [A, H, K, 2, 2].

    Raises:
        ValueError: wrong shape, non-finite samples (checked unless traced), K > S, bad settings.
    """
    samples = jnp.asarray(samples)
    if not jnp.issubdtype(samples.dtype, jnp.floating):
        samples = samples.astype(jnp.result_type(float))
    _check_samples(samples)
    a, s, h, _ = samples.shape
    if not 1 <= num_components <= s:
        raise ValueError(f"num_components must be in [1, samples = {s}], got {num_components}")
    if num_iters < 0:
        raise ValueError(f"num_iters must be >= 0, got {num_iters}")
    if not (min_std > 0 and prior_counts > 0):
        raise ValueError(f"min_std and prior_counts must be positive, got {min_std}, {prior_counts}")
    chunk = default_chunk_size(h, s, num_components) if chunk_size is None else int(chunk_size)
    if chunk < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    return _summarise(samples, rng_key, num_components, num_iters, min(chunk, a), float(min_std), float(prior_counts))


def single_gaussian(samples: jax.Array, min_std: float = MIN_STD) -> TrajectoryMixture:
    """K = 1 moment match per (agent, step): the sample mean and the (1 / S) sample covariance plus
    ``min_std² I`` (the floor of :func:`summarise_samples`; 0 for the bare moments).

    Args:
        samples: [A, S, H, 2] metres.

    Returns:
        TrajectoryMixture with weights [A, H, 1] (ones), means [A, H, 1, 2], covariances [A, H, 1, 2, 2].
    """
    samples = jnp.asarray(samples)
    _check_samples(samples)
    if min_std < 0:
        raise ValueError(f"min_std must be >= 0, got {min_std}")
    mean = jnp.mean(samples, axis=1)  # [A, H, 2]
    centred = samples - mean[:, None]
    cov = jnp.einsum("ashi,ashj->ahij", centred, centred) / samples.shape[1]
    cov = cov + min_std**2 * jnp.eye(2, dtype=cov.dtype)
    return TrajectoryMixture(
        weights=jnp.ones((*mean.shape[:-1], 1), mean.dtype), means=mean[..., None, :], covariances=cov[..., None, :, :]
    )
