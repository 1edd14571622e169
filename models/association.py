"""Possibly hidden pedestrians as PDA slots: existence I_m, state s_m, association c_l, padded observations.

One step of the pedestrian part of the scene model (:class:`~navsds.models.scene.SceneModel` adds the
ego and the observed objects and chains the steps into an episode): the slots' Gaussian-sum prior, the
visibility of each slot through the :class:`~navsds.models.visibility.Visibility` protocol, and the
paper's product of mixtures over the observation slots (:class:`PDA`). The slot dynamics are a part
of their own (:class:`Dynamics`). The pure functions here are shared by the NumPyro model, the CAVI
guide (:mod:`navsds.inference.guides.slots`) and the filter (:mod:`navsds.inference.slot_filter`).
The equations, the sites and what is left out: ``docs/models/occlusion.rst``.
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

from navsds.models.submodel import submodel_scope
from navsds.models.visibility import OcclusionPolygons, Polygons, Visibility, points_inside_halfplanes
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
    """[P] bool: point [P, 2] strictly inside some valid box [N, 5] (cx, cy, heading, length, width),
    by the boxes' half-planes (:func:`box_halfplanes`)."""
    return jnp.any(points_inside_halfplanes(points, box_halfplanes(boxes, valid)), axis=0)


def box_halfplanes(boxes: jax.Array, valid: jax.Array) -> jax.Array:
    """[N, 4, 3] half-planes of oriented boxes [N, 5]: p strictly inside box n iff all four
    ``a p_x + b p_y + c > 0`` (:func:`~navsds.models.visibility.points_inside_halfplanes`); an invalid
    box contains nothing."""
    c, s = jnp.cos(boxes[:, 2]), jnp.sin(boxes[:, 2])
    cx, cy, hl, hw = boxes[:, 0], boxes[:, 1], 0.5 * boxes[:, 3], 0.5 * boxes[:, 4]
    along0 = c * cx + s * cy  # along(p) = c px + s py - along0, across(p) = -s px + c py - across0
    across0 = -s * cx + c * cy
    rows = [(-c, -s, hl + along0), (c, s, hl - along0), (s, -c, hw + across0), (-s, c, hw - across0)]
    planes = jnp.stack([jnp.stack(r, -1) for r in rows], 1)  # [N, 4, 3]
    never = jnp.array([0.0, 0.0, -1.0], planes.dtype)
    return jnp.where(valid[:, None, None], planes, never)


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
        """Emit ``{name}/assoc`` (enumerated; absent when M = 1), ``{name}/flag`` and ``{name}/obs`` in
        the plate ``observation_slots`` of L observation slots (dim -1). Per pedestrian slot m:
        ``exists[m]``, ``positions[m]`` [..., 2] and ``visible[m]`` bool (broadcastable, enumerated dims
        on the left). ``flag`` / ``obs`` None: sampled."""
        m = len(exists)
        with submodel_scope(self.name), numpyro.plate("observation_slots", num_obs_slots, dim=-1):
            if m > 1:
                c = numpyro.sample(
                    "assoc", dist.Categorical(logits=jnp.zeros(m, ego.dtype)), infer={"enumerate": "parallel"}
                )
            else:  # one pedestrian slot: c_l = 0 surely (numpyro cannot enumerate a one-value site)
                c = jnp.zeros((), jnp.int32)
            detect = sum(jnp.where(c == j, jnp.asarray(exists[j], bool) & visible[j], False) for j in range(m))
            where = sum(jnp.where((c == j)[..., None], positions[j], 0.0) for j in range(m))
            prob = jnp.where(detect, self.p_detect, self.p_false)
            f = numpyro.sample(
                "flag", dist.Bernoulli(probs=prob), obs=None if flag is None else jnp.asarray(flag, ego.dtype)
            )
            on = (jnp.asarray(f) == 1)[..., None]
            loc = jnp.where(on, jnp.where(detect[..., None], where, ego), self.padding)
            scale = jnp.where(on, jnp.where(detect[..., None], self.obs_std, self.clutter_std), self.obs_std)
            numpyro.sample("obs", dist.Normal(loc, scale).to_event(1), obs=obs)


# --------------------------------------------------------------------------------------------------
# The pedestrian slots


@dataclass(frozen=True)
class PedestrianSlots:
    """M slots for possibly hidden pedestrians with their observations (``docs/models/occlusion.rst``).

    Attributes:
        dynamics: slot dynamics (:class:`Dynamics`), e.g. :class:`ConstantPosition`.
        visibility: what the ego cannot see (:class:`~navsds.models.visibility.Visibility`); its
            regions place the slots at t = 0.
        association: the :class:`PDA` observation model.
        slots_per_region: slots per visibility region at t = 0 (M = regions x this).
        prior_exists: P(I_m = 1) at t = 0.
        points_per_axis: n, Gauss-Hermite nodes per axis of the Gaussian sum (K = n^2).
        spread: a in (0, 1], how far the components' nodes spread (1: point masses).
        visibility_points: n', Gauss-Hermite points per axis over each component for its visible
            fraction in the CAVI (1: the visibility at the node only, A2).
        min_var: m^2 added to each region piece's covariance.
        exclude_boxes: weight 0 for components centred inside an observed vehicle box.
        name: the scope of the sites.
    """

    dynamics: Dynamics = field(default_factory=ConstantPosition)
    visibility: Visibility = field(default_factory=OcclusionPolygons)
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

    def initial_prior(self, regions: Polygons) -> SlotPrior:
        """The t = 0 prior from the step-0 visibility regions [K] (M = K * slots_per_region slots)."""
        mean, cov, valid = polygon_slot_gaussians(regions, self.slots_per_region, min_var=self.min_var)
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

    # --- the sites, each under this sub-model's scope ------------------------------------------------

    def existence(self, logit_exists: jax.Array) -> list[jax.Array]:
        """Emit ``exists_m`` ~ Bernoulli(logits ``logit_exists`` [M]), enumerated; returns them."""
        return [self._exists(j, logit_exists) for j in range(logit_exists.shape[0])]

    def component_states(self, comps: SlotComponents, full_state: bool = False) -> list[jax.Array]:
        """Emit each slot's draw from its Gaussian sum: ``component_m`` (enumerated) and, for spread < 1,
        ``state_m`` ~ N(x_mk, R_m); returns the states [..., 2] (positions), or with ``full_state``
        [..., D] (the episode's first step: the dynamics need the whole state).

        At spread = 1 the position is a point mass on the node; the rest of a state with D > 2 is then
        ``motion_m`` ~ N(x_mk, R_m) on those dims (the component's position and cross covariances vanish)."""
        return [self._component_state(j, comps, full_state) for j in range(comps.nodes.shape[0])]

    def _exists(self, j: int, logit_exists: jax.Array) -> jax.Array:
        return numpyro.sample(
            f"exists_{j}", dist.Bernoulli(logits=logit_exists[j]), infer={"enumerate": "parallel"}
        )

    def _component_state(self, j: int, comps: SlotComponents, full_state: bool) -> jax.Array:
        d = comps.nodes.shape[-1] if full_state else 2
        z = numpyro.sample(f"component_{j}", dist.Categorical(logits=comps.log_w[j]), infer={"enumerate": "parallel"})
        node = comps.nodes[j, :, :d][z]
        if self.spread < 1.0:
            cov = comps.comp_cov[j, :d, :d]
            return numpyro.sample(f"state_{j}", dist.MultivariateNormal(node, covariance_matrix=cov))
        if d > 2:
            rest = dist.MultivariateNormal(node[..., 2:], covariance_matrix=comps.comp_cov[j, 2:, 2:])
            return jnp.concatenate([node[..., :2], numpyro.sample(f"motion_{j}", rest)], -1)
        return node

    def observe(
        self,
        exists: Sequence[jax.Array],
        positions: Sequence[jax.Array],
        field: object,
        ego: jax.Array,
        flag: jax.Array | None,
        obs: jax.Array | None,
    ) -> None:
        """The step's observations given each slot's existence and position [..., 2]: the visibility
        of every position in the step's ``field``, then the PDA sites. A visibility that answers a
        probability (not an indicator) makes each slot's detectability a Bernoulli site
        ``visible_m``, enumerated."""
        visible = []
        for j, pos in enumerate(positions):
            p = self.visibility.detection_probability(field, pos.reshape(-1, 2)).reshape(pos.shape[:-1])
            if p.dtype != jnp.bool_:
                v = numpyro.sample(f"visible_{j}", dist.Bernoulli(probs=p), infer={"enumerate": "parallel"})
                p = jnp.asarray(v, bool)
            visible.append(p)
        self.association(exists, positions, visible, ego, flag, obs, self.association.obs_slots(len(positions)))

    def __call__(
        self,
        prior: SlotPrior,
        field: object,
        ego: jax.Array,
        boxes: jax.Array,
        box_valid: jax.Array,
        flag: jax.Array | None,
        obs: jax.Array | None,
    ) -> None:
        """Emit one step under the scope ``name``: per slot ``exists_m``, ``component_m`` (both
        enumerated) and, for spread < 1, the position ``state_m`` ~ N(H x_mk, H R_m H^T); then the
        observations (:meth:`observe`). ``field``: the step's visibility field. Per-slot sites, not a
        plate: every observation slot depends on every pedestrian slot through c_l, so the slots are
        not conditionally independent and enumeration must see them apart."""
        comps = self.components(prior, boxes, box_valid)
        with submodel_scope(self.name):
            exists, positions = [], []
            for j in range(comps.nodes.shape[0]):  # slot by slot, each slot's sites together
                exists.append(self._exists(j, prior.logit_exists))
                positions.append(self._component_state(j, comps, full_state=False))
            self.observe(exists, positions, field, ego, flag, obs)
