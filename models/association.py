"""Possibly hidden pedestrians as PDA slots: existence I_m, state s_m, association c_l, padded observations.

One time step of the pedestrian part of the scene model (:class:`~navsds.models.scene.SceneModel`
adds the ego and the observed objects, and chains steps through the slots' dynamics).

Latents (M pedestrian slots, L observation slots)
--------------------------------------------------
- existence ``I_m ~ Bernoulli(pi_m)``; ``pi_m`` is the slot's prior (``prior_exists`` at t = 0, the
  filtered ``P(I_m = 1)`` afterwards: I is constant over an episode);
- state ``s_m`` in R^D (position = its first two coordinates, ``H s``), with the prior of the step a
  *Gaussian sum* of the step's predicted Gaussian ``N(mu_m, Sigma_m)``: a component ``z_m ~ Cat(w)``
  over ``K = n^2`` tensor Gauss-Hermite nodes ``x_mk`` spread by ``spread`` = a in (0, 1] along the
  position marginal, ``s_m | z_m = k ~ N(x_mk, R_m)`` with
  ``R_m = Sigma - a^2 Sigma H^T (H Sigma H^T)^-1 H Sigma``, so the mixture keeps the mean and covariance
  of ``N(mu_m, Sigma_m)``. ``a = 1`` makes the positions point masses on the nodes (a quadrature of
  the Gaussian), the representation under which every quantity is exactly enumerable. Nodes inside
  an observed vehicle box get weight 0 (a pedestrian is never inside a car);
- association ``c_l ~ Uniform{1..M}``, one per observation slot, independent (the PDA relaxation:
  two slots may name the same pedestrian; nothing forces a one-to-one matching).

Observation model (the paper's product of mixtures)
---------------------------------------------------
With ``d_m = I_m v(H s_m)`` (a slot is *detectable* iff it exists and its position is visible;
``v(p) = 1 - hidden(ego, boxes, p)`` from the polygon visibility model), the L slots' flags
``f_l = o^I_l`` and positions ``y_l = o^ped_l`` have the likelihood

    p(o_{1:L} | I, s) = prod_l sum_m (1/M) g(o_l | I_m, s_m),

    g(o_l | I_m, s_m) = f_l     [ d_m p_d N(y_l; H s_m, sigma^2 I) + (1 - d_m) p_fa kappa(y_l) ]
                      + (1-f_l) [ d_m (1 - p_d) + (1 - d_m)(1 - p_fa) ] N(y_l; padding, sigma^2 I),

- ``p_d`` (``p_detect``): a detectable pedestrian's slot is flagged; ``p_fa`` (``p_false``): a slot
  whose pedestrian is not detectable is flagged anyway (a false alarm), its position then drawn from
  the clutter density ``kappa(y) = N(y; ego, clutter_std^2 I)`` (broad, independent of s);
- ``N(y; H s, sigma^2)`` with ``sigma = obs_std`` is the narrow Gaussian that stands in for the
  Dirac delta of an exact position report; an unflagged slot carries the padding value, blurred the
  same way, whoever its pedestrian is;
- negative evidence: an *unflagged* slot l whose pedestrian c_l = m is detectable has probability
  ``1 - p_d`` against ``1 - p_fa`` for an undetectable one, so each unflagged slot contributes
  ``sum_m (1/M)[d_m (1 - p_d) + (1 - d_m)(1 - p_fa)]``. Given ``I_m = 1`` and a visible ``s_m`` and no
  flagged slot near ``s_m``, the evidence for ``I_m = 1`` falls by a factor of about
  ``(1 - (p_d - p_fa)/M)^{L - K}`` per step (K flagged slots): about ``e^{-1}`` per step for
  ``L = M``. That is the "should have seen it" term: it makes ``P(I_m)`` fall, step after step,
  once the region is revealed and stays empty; and through ``v(H s_m)`` it moves the slot's belief
  into what stays hidden. Its strength is fixed by L / M and p_d together (a property of the
  product of mixtures, not a tuning knob).

Putting the pieces together, one step's joint density is

    p(I, z, s, c, o) = prod_m p(I_m) w_{m z_m} N(s_m; x_{m z_m}, R_m)  prod_l (1/M) g(o_l | I_{c_l}, s_{c_l}),

and summing c out gives the product of mixtures above. With one pedestrian slot (M = 1) c is
certain and the model emits no association site.

The pure functions here (:func:`gaussian_sum` on :func:`~navsds.numerics.quadrature.gauss_hermite`,
:func:`polygon_slot_gaussians`, :func:`points_in_boxes`, :func:`box_halfplanes` / :func:`pad_halfplanes` —
the boxes in the half-plane form of :func:`~navsds.models.visibility.polygon_halfplanes`, tested by
:func:`~navsds.models.visibility.points_inside_halfplanes` — :meth:`PDA.slot_log_likelihood`) are shared by the
NumPyro model, the CAVI guide (:mod:`navsds.inference.guides.slots`) and the filter
(:mod:`navsds.inference.slot_filter`). The NumPyro model emits the exact model above; the CAVI
guide's two approximations of the visibility indicator are stated there.

Left out: slots are born only from the step-0 regions (a pedestrian behind a car the ego first sees
later has no slot, and its reports are explained as false alarms); clutter has no memory (a report
repeated at one place is i.i.d. clutter to the model).

Dynamics are a swappable part (the :class:`Dynamics` protocol): :class:`ConstantPosition` (the
paper's ``s_t = s_{t-1} + noise``) and :class:`ConstantVelocity`; a fitted rSLDS plugs in by
offering the same three members.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist

from navsds.models.visibility import OcclusionPolygons, Polygons, points_hidden
from navsds.numerics.constants import IMPOSSIBLE
from navsds.numerics.quadrature import gauss_hermite
from navsds.numerics.small_linalg import chol2

# --------------------------------------------------------------------------------------------------
# Dynamics


class Dynamics(Protocol):
    """Linear-Gaussian (or moment-propagated) slot dynamics. State [..., D], position = first two dims.

    ``initial`` lifts a position Gaussian (the polygon prior) to the state; ``predict`` propagates
    a Gaussian belief one step; ``transition`` is the step's distribution for sampling episodes.
    A fitted rSLDS offers ``predict`` by moment-matching its modes' predictions:
    :class:`~navsds.models.slds_slot_dynamics.SLDSSlotDynamics`.
    """

    state_dim: int

    def initial(self, mean: jax.Array, cov: jax.Array) -> tuple[jax.Array, jax.Array]: ...

    def predict(self, mean: jax.Array, cov: jax.Array) -> tuple[jax.Array, jax.Array]: ...

    def transition(self, state: jax.Array) -> dist.Distribution: ...


@dataclass(frozen=True)
class ConstantPosition:
    """``s_t = s_{t-1} + N(0, std^2 I)`` (the paper's hidden-pedestrian dynamics). State = position.

    Attributes:
        std: metres per step (0.1 m at 10 Hz: about 1 m/s of drift over a second).
    """

    std: float = 0.1
    state_dim: int = field(default=2, init=False)

    def __post_init__(self) -> None:
        if not self.std > 0:
            raise ValueError(f"ConstantPosition.std must be positive, got {self.std}")

    def initial(self, mean: jax.Array, cov: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The position Gaussian itself: ``mean`` [..., 2], ``cov`` [..., 2, 2]."""
        return mean, cov

    def predict(self, mean: jax.Array, cov: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``(mean, cov + std^2 I)`` for ``mean`` [..., 2], ``cov`` [..., 2, 2]."""
        return mean, cov + self.std**2 * jnp.eye(2, dtype=cov.dtype)

    def transition(self, state: jax.Array) -> dist.Distribution:
        return dist.Normal(state, self.std).to_event(1)


@dataclass(frozen=True)
class ConstantVelocity:
    """State ``[x, y, vx, vy]``: ``p_t = p_{t-1} + v_{t-1} dt``, ``v_t = v_{t-1}``, plus white-noise
    acceleration of ``accel_std`` m/s^2 (the discretised Wiener-velocity model).

    Attributes:
        accel_std: m/s^2.
        velocity_std: m/s, prior spread of the velocity of a pedestrian nobody has seen (mean 0).
        dt: seconds per step.
    """

    accel_std: float = 1.0
    velocity_std: float = 1.0
    dt: float = 0.1
    state_dim: int = field(default=4, init=False)

    def __post_init__(self) -> None:
        for key in ("accel_std", "velocity_std", "dt"):
            if not getattr(self, key) > 0:
                raise ValueError(f"ConstantVelocity.{key} must be positive, got {getattr(self, key)}")

    def _matrices(self, dtype) -> tuple[jax.Array, jax.Array]:
        dt, eye = self.dt, jnp.eye(2, dtype=dtype)
        f = jnp.block([[eye, dt * eye], [jnp.zeros_like(eye), eye]])
        q = self.accel_std**2 * jnp.block([[dt**3 / 3 * eye, dt**2 / 2 * eye], [dt**2 / 2 * eye, dt * eye]])
        return f, q

    def initial(self, mean: jax.Array, cov: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``mean`` [..., 2], ``cov`` [..., 2, 2] -> [..., 4], [..., 4, 4]: velocity 0 +- velocity_std."""
        zeros = jnp.zeros_like(mean)
        full_mean = jnp.concatenate([mean, zeros], -1)
        vel = jnp.broadcast_to(self.velocity_std**2 * jnp.eye(2, dtype=cov.dtype), cov.shape)
        top = jnp.concatenate([cov, jnp.zeros_like(cov)], -1)
        bottom = jnp.concatenate([jnp.zeros_like(cov), vel], -1)
        return full_mean, jnp.concatenate([top, bottom], -2)

    def predict(self, mean: jax.Array, cov: jax.Array) -> tuple[jax.Array, jax.Array]:
        f, q = self._matrices(cov.dtype)
        return mean @ f.T, f @ cov @ f.T + q

    def transition(self, state: jax.Array) -> dist.Distribution:
        f, q = self._matrices(state.dtype)
        return dist.MultivariateNormal(state @ f.T, covariance_matrix=q)


# --------------------------------------------------------------------------------------------------
# Priors from occlusion polygons, Gaussian sums


class SlotPrior(NamedTuple):
    """The slots' prior at one step.

    Attributes:
        logit_exists: [M] log-odds of I_m = 1 (IMPOSSIBLE for a slot without a region: padding).
            Log-odds, not a probability, so that a filtered belief of 1 - 1e-20 stays distinct from 1.
        mean: [M, D] E[s_m] (metres, m/s).
        cov: [M, D, D] Cov[s_m].
    """

    logit_exists: jax.Array
    mean: jax.Array
    cov: jax.Array

    @property
    def p_exists(self) -> jax.Array:
        """[M] P(I_m = 1)."""
        return jax.nn.sigmoid(self.logit_exists)


def _triangle_lattice(n: int) -> np.ndarray:
    """[n^2, 2] barycentric (a, b) of the centroids of the n^2 equal sub-triangles of a triangle."""
    up = [((i + 1 / 3) / n, (j + 1 / 3) / n) for i in range(n) for j in range(n - i)]
    down = [((i + 2 / 3) / n, (j + 2 / 3) / n) for i in range(n) for j in range(n - i - 1)]
    return np.array(up + down)


def _polygon_gaussians(vertices: jax.Array, slots: int, lattice: jax.Array, min_var: float):
    """One convex polygon [V, 2] -> S slot Gaussians (means [S, 2], covs [S, 2, 2]); see
    :func:`polygon_slot_gaussians`."""
    v0 = vertices[0]
    a, b = vertices[1:-1] - v0, vertices[2:] - v0  # [V - 2, 2] fan triangles (v0, v_i, v_{i+1})
    area = 0.5 * jnp.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])  # [V - 2] (0 for a repeated vertex)
    pts = v0 + lattice[None, :, :1] * a[:, None] + lattice[None, :, 1:] * b[:, None]  # [V - 2, n^2, 2]
    w = jnp.broadcast_to(area[:, None] / lattice.shape[0], pts.shape[:2]).reshape(-1)
    pts = pts.reshape(-1, 2)
    total = jnp.maximum(jnp.sum(w), 1e-12)
    mean = w @ pts / total
    centred = pts - mean
    cov = jnp.einsum("p,pi,pj->ij", w, centred, centred) / total
    # Split along the principal axis into S pieces of equal area: slot centres spread along the
    # shadow (near the occluder and far from it), each with its own piece's second moments.
    _, vecs = jnp.linalg.eigh(cov)
    proj = centred @ vecs[:, -1]
    order = jnp.argsort(proj)
    cum = jnp.cumsum(w[order]) - 0.5 * w[order]
    group = (
        jnp.zeros(pts.shape[0], jnp.int32)
        .at[order]
        .set(jnp.clip(jnp.floor(slots * cum / total).astype(jnp.int32), 0, slots - 1))
    )
    member = jax.nn.one_hot(group, slots, dtype=w.dtype) * w[:, None]  # [P, S]
    mass = jnp.maximum(jnp.sum(member, 0), 1e-12)
    means = member.T @ pts / mass[:, None]
    d = pts[None] - means[:, None]  # [S, P, 2]
    covs = jnp.einsum("ps,spi,spj->sij", member, d, d) / mass[:, None, None]
    return means, covs + min_var * jnp.eye(2, dtype=covs.dtype)


def polygon_slot_gaussians(
    polygons: Polygons, slots_per_region: int, resolution: int = 8, min_var: float = 0.05
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``slots_per_region`` Gaussians per occlusion polygon, fitted to equal-area pieces of it.

    Each convex polygon (``vertices`` [K, V, 2]) is fan-triangulated and covered by ``resolution^2``
    equal-area sub-triangle centroids per triangle; the points are split by their coordinate along
    the polygon's principal axis into ``S = slots_per_region`` pieces of equal area, and each piece
    gives a mean and covariance (its second moments, plus ``min_var`` m^2 on the diagonal so that a
    thin shadow still yields a proper Gaussian).

    Returns:
        means [K * S, 2], covs [K * S, 2, 2] (metres) and valid [K * S] bool (polygon k, piece j at
        row k * S + j).
    """
    lattice = jnp.asarray(_triangle_lattice(resolution), polygons.vertices.dtype)
    means, covs = jax.vmap(lambda v: _polygon_gaussians(v, slots_per_region, lattice, min_var))(polygons.vertices)
    k = polygons.vertices.shape[0]
    valid = jnp.repeat(polygons.valid, slots_per_region)
    return means.reshape(k * slots_per_region, 2), covs.reshape(k * slots_per_region, 2, 2), valid


def gaussian_sum(
    mean: jax.Array, cov: jax.Array, points_per_axis: int, spread: float
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Split ``N(mean [M, D], cov [M, D, D])`` along its position marginal into K = n^2 components.

    Node k is ``x_k = mean + spread * cov H^T L^-T xi_k`` (``L L^T = H cov H^T``, ``xi_k`` the
    Gauss-Hermite nodes), every component has covariance ``R = cov - spread^2 cov H^T (H cov H^T)^-1 H cov``,
    and the weighted mixture has exactly ``mean`` and ``cov``.

    Returns:
        nodes [M, K, D], log_w [K] (normalised), comp_cov [M, D, D].
    """
    xi, log_w = gauss_hermite(points_per_axis)
    xi = jnp.asarray(xi, mean.dtype)
    chol = chol2(cov[..., :2, :2])  # [M, 2, 2]
    cross = cov[..., :, :2]  # [M, D, 2] = cov H^T
    # cov H^T L^-T, with L^-1 in closed form (lower triangular)
    l11, l21, l22 = chol[..., 0, 0], chol[..., 1, 0], chol[..., 1, 1]
    l_inv = jnp.stack([jnp.stack([1 / l11, jnp.zeros_like(l11)], -1), jnp.stack([-l21 / (l11 * l22), 1 / l22], -1)], -2)
    gain = jnp.sum(cross[..., :, None, :] * l_inv[..., None, :, :], -1)  # cross @ l_inv^T
    # broadcast-and-sum, not einsum / matmul: XLA's CPU dot for a batch of tiny matrices is slow
    nodes = mean[:, None, :] + spread * jnp.sum(gain[:, None, :, :] * xi[None, :, None, :], -1)
    comp_cov = cov - spread**2 * jnp.sum(gain[:, :, None, :] * gain[:, None, :, :], -1)
    return nodes, jnp.asarray(log_w, mean.dtype), 0.5 * (comp_cov + jnp.swapaxes(comp_cov, -1, -2))


def points_in_boxes(boxes: jax.Array, valid: jax.Array, points: jax.Array) -> jax.Array:
    """[P] bool: point [P, 2] strictly inside some valid box [N, 5] (cx, cy, heading, length, width)."""
    d = points[:, None, :] - boxes[None, :, :2]  # [P, N, 2]
    c, s = jnp.cos(boxes[:, 2]), jnp.sin(boxes[:, 2])
    along = c * d[..., 0] + s * d[..., 1]
    across = -s * d[..., 0] + c * d[..., 1]
    inside = (jnp.abs(along) < 0.5 * boxes[:, 3]) & (jnp.abs(across) < 0.5 * boxes[:, 4])
    return jnp.any(inside & valid[None], axis=1)


def box_halfplanes(boxes: jax.Array, valid: jax.Array) -> jax.Array:
    """[N, 4, 3] half-planes of oriented boxes [N, 5]: p strictly inside box n iff all four
    ``a p_x + b p_y + c > 0`` (the test of :func:`points_in_boxes`); an invalid box contains nothing."""
    c, s = jnp.cos(boxes[:, 2]), jnp.sin(boxes[:, 2])
    cx, cy, hl, hw = boxes[:, 0], boxes[:, 1], 0.5 * boxes[:, 3], 0.5 * boxes[:, 4]
    along0 = c * cx + s * cy  # along(p) = c px + s py - along0, across(p) = -s px + c py - across0
    across0 = -s * cx + c * cy
    rows = [(-c, -s, hl + along0), (c, s, hl - along0), (s, -c, hw + across0), (-s, c, hw - across0)]
    planes = jnp.stack([jnp.stack(r, -1) for r in rows], 1)  # [N, 4, 3]
    never = jnp.array([0.0, 0.0, -1.0], planes.dtype)
    return jnp.where(valid[:, None, None], planes, never)


def pad_halfplanes(planes: jax.Array, edges: int) -> jax.Array:
    """``planes`` [K, E, 3] with always-true half-planes (0, 0, 1) appended up to ``edges`` edges."""
    k, e = planes.shape[:2]
    fill = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], planes.dtype), (k, edges - e, 3))
    return jnp.concatenate([planes, fill], 1)


class SlotComponents(NamedTuple):
    """The step's Gaussian-sum prior of every slot (see :func:`gaussian_sum`).

    Attributes:
        nodes: [M, K, D] component means.
        log_w: [M, K] log component weights, normalised (IMPOSSIBLE inside vehicle boxes).
        comp_cov: [M, D, D] the components' shared covariance.
    """

    nodes: jax.Array
    log_w: jax.Array
    comp_cov: jax.Array


# --------------------------------------------------------------------------------------------------
# Association and observation


@dataclass(frozen=True)
class PDA:
    """Probabilistic data association of L observation slots with M pedestrian slots (module docstring).

    Attributes:
        num_obs_slots: L (None: L = M).
        p_detect: p_d, P(flagged | the slot's pedestrian exists and is visible).
        p_false: p_fa, P(flagged | it does not exist or is hidden): a false alarm.
        obs_std: metres, sigma of the narrow Gaussian standing in for the Dirac delta of o^ped.
        clutter_std: metres, spread of a false alarm's position around the ego (the clutter density).
        padding: value of o^ped in an unflagged slot.
        name: site-name prefix.
    """

    num_obs_slots: int | None = None
    p_detect: float = 0.99
    p_false: float = 1e-3
    obs_std: float = 0.05
    clutter_std: float = 30.0
    padding: float = 0.0
    name: str = "pda"

    def __post_init__(self) -> None:
        if self.num_obs_slots is not None and self.num_obs_slots < 1:
            raise ValueError(f"PDA.num_obs_slots must be >= 1 (or None), got {self.num_obs_slots}")
        for key in ("p_detect", "p_false"):
            if not 0.0 < getattr(self, key) < 1.0:
                raise ValueError(f"PDA.{key} must be in (0, 1), got {getattr(self, key)}")
        if not self.p_detect > self.p_false:
            raise ValueError(f"PDA.p_detect ({self.p_detect}) must exceed p_false ({self.p_false})")
        for key in ("obs_std", "clutter_std"):
            if not getattr(self, key) > 0:
                raise ValueError(f"PDA.{key} must be positive, got {getattr(self, key)}")

    def obs_slots(self, num_slots: int) -> int:
        """L for M = ``num_slots`` pedestrian slots."""
        return num_slots if self.num_obs_slots is None else self.num_obs_slots

    def clutter_log_density(self, obs: jax.Array, ego: jax.Array) -> jax.Array:
        """[L] log kappa(y_l) for ``obs`` [L, 2] and ``ego`` [2]."""
        return dist.Normal(ego, self.clutter_std).log_prob(obs).sum(-1)

    def slot_log_likelihood(
        self, flag: jax.Array, obs: jax.Array, ego: jax.Array, detectable: jax.Array, positions: jax.Array
    ) -> jax.Array:
        """[..., L, M] log g(o_l | I_m, s_m): the exact per-pair term of the product of mixtures.

        Args:
            flag: [L] o^I (0/1). obs: [L, 2] o^ped. ego: [2].
            detectable: [..., M] d_m = I_m v(H s_m) (0/1). positions: [..., M, 2] H s_m.
        """
        on = jnp.asarray(flag, bool)[:, None]  # [L, 1]
        d = jnp.asarray(detectable, bool)[..., None, :]  # [..., 1, M]
        log_n = dist.Normal(positions[..., None, :, :], self.obs_std).log_prob(obs[:, None, :]).sum(-1)
        log_clutter = self.clutter_log_density(obs, ego)[:, None]
        hit = jnp.where(d, jnp.log(self.p_detect) + log_n, jnp.log(self.p_false) + log_clutter)
        pad = dist.Normal(self.padding, self.obs_std).log_prob(obs).sum(-1)[:, None]
        miss = jnp.where(d, jnp.log1p(-self.p_detect), jnp.log1p(-self.p_false)) + pad
        return jnp.where(on, hit, miss)

    def __call__(
        self,
        exists: Sequence[jax.Array],
        positions: Sequence[jax.Array],
        visible: Sequence[jax.Array],
        ego: jax.Array,
        flag: jax.Array | None,
        obs: jax.Array | None,
        num_obs_slots: int,
    ) -> None:
        """Emit ``{name}/assoc`` (enumerated; absent when M = 1), ``{name}/flag`` and ``{name}/obs`` in the plate
        ``{name}/slots`` of L observation slots (dim -1). Per pedestrian slot m: ``exists[m]``,
        ``positions[m]`` [..., 2] and ``visible[m]`` (broadcastable, enumerated dims on the left).
        ``flag`` / ``obs`` None: sampled."""
        m = len(exists)
        with numpyro.plate(f"{self.name}/slots", num_obs_slots, dim=-1):
            if m > 1:
                c = numpyro.sample(
                    f"{self.name}/assoc",
                    dist.Categorical(logits=jnp.zeros(m, ego.dtype)),
                    infer={"enumerate": "parallel"},
                )
            else:  # one pedestrian slot: c_l = 0 surely (numpyro cannot enumerate a one-value site)
                c = jnp.zeros((), jnp.int32)
            detect = sum(jnp.where(c == j, jnp.asarray(exists[j], bool) & visible[j], False) for j in range(m))
            where = sum(jnp.where((c == j)[..., None], positions[j], 0.0) for j in range(m))
            prob = jnp.where(detect, self.p_detect, self.p_false)
            f = numpyro.sample(
                f"{self.name}/flag",
                dist.Bernoulli(probs=prob),
                obs=None if flag is None else jnp.asarray(flag, ego.dtype),
            )
            on = (jnp.asarray(f) == 1)[..., None]
            loc = jnp.where(on, jnp.where(detect[..., None], where, ego), self.padding)
            scale = jnp.where(on, jnp.where(detect[..., None], self.obs_std, self.clutter_std), self.obs_std)
            numpyro.sample(f"{self.name}/obs", dist.Normal(loc, scale).to_event(1), obs=obs)


# --------------------------------------------------------------------------------------------------
# The pedestrian slots


@dataclass(frozen=True)
class PedestrianSlots:
    """M slots for possibly hidden pedestrians with their observations (module docstring).

    Attributes:
        dynamics: slot dynamics (:class:`Dynamics`), e.g. :class:`ConstantPosition`.
        visibility: the polygon visibility model (reach of the shadows).
        association: the :class:`PDA` observation model.
        slots_per_region: slots per occlusion polygon at t = 0 (M = regions x this).
        prior_exists: P(I_m = 1) at t = 0.
        points_per_axis: n, Gauss-Hermite nodes per axis of the Gaussian sum (K = n^2).
        spread: a in (0, 1], how far the components' nodes spread (1: point masses).
        visibility_points: n', Gauss-Hermite points per axis over each component for its visible
            fraction in the CAVI (1: the visibility at the node only, A2).
        min_var: m^2 added to each polygon piece's covariance.
        exclude_boxes: weight 0 for components centred inside an observed vehicle box.
        name: site-name prefix.
    """

    dynamics: Dynamics = field(default_factory=ConstantPosition)
    visibility: OcclusionPolygons = field(default_factory=OcclusionPolygons)
    association: PDA = field(default_factory=PDA)
    slots_per_region: int = 2
    prior_exists: float = 0.5
    points_per_axis: int = 3
    spread: float = 0.9
    visibility_points: int = 1
    min_var: float = 0.05
    exclude_boxes: bool = True
    name: str = "slots"

    def __post_init__(self) -> None:
        if self.slots_per_region < 1:
            raise ValueError(f"PedestrianSlots.slots_per_region must be >= 1, got {self.slots_per_region}")
        if not 0.0 < self.prior_exists < 1.0:
            raise ValueError(f"PedestrianSlots.prior_exists must be in (0, 1), got {self.prior_exists}")
        if self.points_per_axis < 1:
            raise ValueError(f"PedestrianSlots.points_per_axis must be >= 1, got {self.points_per_axis}")
        if self.visibility_points < 1:
            raise ValueError(f"PedestrianSlots.visibility_points must be >= 1, got {self.visibility_points}")
        if not 0.0 < self.spread <= 1.0:
            raise ValueError(f"PedestrianSlots.spread must be in (0, 1], got {self.spread}")
        if not self.min_var > 0:
            raise ValueError(f"PedestrianSlots.min_var must be positive, got {self.min_var}")

    @property
    def num_components(self) -> int:
        return self.points_per_axis**2

    def initial_prior(self, polygons: Polygons) -> SlotPrior:
        """The t = 0 prior from the step-0 occlusion polygons [K] (M = K * slots_per_region slots)."""
        mean, cov, valid = polygon_slot_gaussians(polygons, self.slots_per_region, min_var=self.min_var)
        state_mean, state_cov = self.dynamics.initial(mean, cov)
        logit = float(np.log(self.prior_exists) - np.log1p(-self.prior_exists))
        logit = jnp.where(valid, logit, IMPOSSIBLE).astype(mean.dtype)
        # a slot without a region keeps a harmless unit Gaussian: it never exists, so nothing reads it
        eye = jnp.eye(state_cov.shape[-1], dtype=mean.dtype)
        state_cov = jnp.where(valid[:, None, None], state_cov, eye)
        state_mean = jnp.where(valid[:, None], state_mean, 0.0)
        return SlotPrior(logit, state_mean, state_cov)

    def components(
        self, prior: SlotPrior, boxes: jax.Array | None = None, box_valid: jax.Array | None = None
    ) -> SlotComponents:
        """The step's Gaussian-sum prior; nodes inside a valid box [N, 5] get weight 0 (if every node
        of a slot is inside, its weights stay the Gauss-Hermite ones)."""
        nodes, log_w, comp_cov = gaussian_sum(prior.mean, prior.cov, self.points_per_axis, self.spread)
        m, k = nodes.shape[:2]
        inside = None
        if self.exclude_boxes and boxes is not None:
            inside = points_in_boxes(boxes, box_valid, nodes[..., :2].reshape(-1, 2)).reshape(m, k)
        return SlotComponents(nodes, self.component_weights(log_w, inside), comp_cov)

    def component_weights(self, log_w: jax.Array, inside: jax.Array | None) -> jax.Array:
        """[M, K] log weights: the Gauss-Hermite ``log_w`` [K] with nodes ``inside`` [M, K] a vehicle box
        cut (IMPOSSIBLE) and the rest renormalised; a slot whose nodes are all inside keeps ``log_w``."""
        if inside is None or not self.exclude_boxes:
            return jnp.broadcast_to(log_w, inside.shape if inside is not None else log_w.shape)
        log_w = jnp.broadcast_to(log_w, inside.shape)
        cut = jnp.where(inside, IMPOSSIBLE, log_w)
        norm = jax.nn.logsumexp(cut, axis=1, keepdims=True)
        return jnp.where(jnp.all(inside, axis=1, keepdims=True), log_w, cut - norm)

    def __call__(
        self,
        prior: SlotPrior,
        polygons: Polygons,
        ego: jax.Array,
        boxes: jax.Array,
        box_valid: jax.Array,
        flag: jax.Array | None,
        obs: jax.Array | None,
    ) -> None:
        """Emit one step: per slot m ``{name}/exists_m``, ``{name}/component_m`` (both enumerated) and,
        for spread < 1, the position ``{name}/state_m`` ~ N(H x_mk, H R_m H^T); then the PDA sites.
        Per-slot sites, not a plate: every observation slot depends on every pedestrian slot through
        c_l, so the slots are not conditionally independent and enumeration must see them apart."""
        comps = self.components(prior, boxes, box_valid)
        m = comps.nodes.shape[0]
        exists, positions, visible = [], [], []
        for j in range(m):
            i = numpyro.sample(
                f"{self.name}/exists_{j}", dist.Bernoulli(logits=prior.logit_exists[j]), infer={"enumerate": "parallel"}
            )
            z = numpyro.sample(
                f"{self.name}/component_{j}", dist.Categorical(logits=comps.log_w[j]), infer={"enumerate": "parallel"}
            )
            loc = comps.nodes[j, :, :2][z]
            if self.spread < 1.0:
                cov = comps.comp_cov[j, :2, :2]
                pos = numpyro.sample(f"{self.name}/state_{j}", dist.MultivariateNormal(loc, covariance_matrix=cov))
            else:
                pos = loc
            hid = points_hidden(polygons, pos.reshape(-1, 2)).reshape(pos.shape[:-1])
            exists.append(i)
            positions.append(pos)
            visible.append(~hid)
        self.association(exists, positions, visible, ego, flag, obs, self.association.obs_slots(m))
