"""Single-pedestrian occlusion reasoning (the paper's first model, the Engstrom et al. 2024 setting):
one possibly hidden pedestrian with an existence variable, on a grid of candidate positions, seen
through a visibility sub-model.

Why a grid: the visibility indicator is neither smooth nor Gaussian, so no parametric family keeps
``p(s | o)`` exact; on a grid every cell's visibility is evaluated exactly, and the posterior over
(I, s) is exact up to the grid's resolution. The generative model and its terms are in
``docs/models/occlusion.rst``; the pure functions here are shared by the NumPyro model, the CAVI
guide and the online filter.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from numpyro.contrib.funsor import markov

from navsds.datasets.types import Scene
from navsds.models.sensor import Sensor, sensor_inputs
from navsds.models.submodel import submodel_scope
from navsds.models.visibility import OcclusionPolygons, Visibility
from navsds.numerics.constants import IMPOSSIBLE


@dataclass(frozen=True)
class PositionGrid:
    """A regular grid of candidate positions, cell centres from ``x_min`` to ``x_max`` (inclusive).

    Attributes:
        x_min, x_max, y_min, y_max: metres.
        spacing: metres between neighbouring cell centres.
    """

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    spacing: float = 0.25

    def __post_init__(self) -> None:
        if not self.spacing > 0:
            raise ValueError(f"PositionGrid.spacing must be positive, got {self.spacing}")
        if not (self.x_max >= self.x_min and self.y_max >= self.y_min):
            raise ValueError(
                f"PositionGrid bounds are empty: x {self.x_min}..{self.x_max}, y {self.y_min}..{self.y_max}"
            )

    @property
    def xs(self) -> np.ndarray:
        """[nx] cell centres along x."""
        return self.x_min + self.spacing * np.arange(int(np.floor((self.x_max - self.x_min) / self.spacing + 1e-9)) + 1)

    @property
    def ys(self) -> np.ndarray:
        """[ny] cell centres along y."""
        return self.y_min + self.spacing * np.arange(int(np.floor((self.y_max - self.y_min) / self.spacing + 1e-9)) + 1)

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.xs), len(self.ys)

    @property
    def size(self) -> int:
        nx, ny = self.shape
        return nx * ny

    @property
    def points(self) -> np.ndarray:
        """[G, 2] cell centres, x-major (cell ``i * ny + j`` is ``(xs[i], ys[j])``)."""
        gx, gy = np.meshgrid(self.xs, self.ys, indexing="ij")
        return np.stack([gx.ravel(), gy.ravel()], -1)


class PedestrianInputs(NamedTuple):
    """Everything the single-pedestrian model conditions on, over T steps.

    Attributes:
        ego_init: [2] ego position before the first step (metres).
        ego_actions: [T, 2] ego velocity commands (m/s).
        occluders: the visibility's occluders with a leading [T] (``Visibility.occluders`` of the boxes,
            e.g. BoxOccluders [T, K, 5]).
        ego: [T, 2] observed ego positions.
        flag: [T] observed o^I (0 or 1).
        obs: [T, 2] observed o^ped (metres; padding where the flag is 0).
    """

    ego_init: jax.Array
    ego_actions: jax.Array
    occluders: Any
    ego: jax.Array
    flag: jax.Array
    obs: jax.Array


def _gaussian_log_kernel(centres: np.ndarray, std: float) -> jax.Array:
    """[n, n] log transition along one axis: Gaussian in the displacement, rows normalised over the
    grid (the walk is truncated to it)."""
    c = jnp.asarray(centres)
    logits = -0.5 * ((c[None, :] - c[:, None]) / std) ** 2
    return logits - jax.nn.logsumexp(logits, axis=1, keepdims=True)


@dataclass(frozen=True)
class SinglePedestrian:
    """The single-pedestrian existence model (module docstring).

    Attributes:
        grid: candidate positions of the pedestrian.
        visibility: what the ego cannot see (:class:`~navsds.models.visibility.Visibility`).
        prior_exists: P(I = 1).
        walk_std: metres per step of the random walk (0.1 m at 10 Hz: about 1 m/s of drift).
        obs_std: metres, width of the Gaussian standing in for the Dirac delta of o^ped.
        p_detect: P(o^I = 1 | I = 1, visible).
        p_false: P(o^I = 1 | I = 0 or hidden).
        ego_std: metres, ego dynamics noise per step.
        padding: value of o^ped when o^I = 0.
        hidden_prior: s_0 uniform over the cells hidden at step 0 (else over the whole grid).
        dt: seconds per step.
        name: scope prefix of the sites.
    """

    grid: PositionGrid
    visibility: Visibility = field(default_factory=OcclusionPolygons)
    prior_exists: float = 0.5
    walk_std: float = 0.1
    obs_std: float = 0.05
    p_detect: float = 0.99
    p_false: float = 1e-3
    ego_std: float = 0.05
    padding: float = 0.0
    hidden_prior: bool = True
    dt: float = 0.1
    name: str = "pedestrian"

    def __post_init__(self) -> None:
        for key in ("prior_exists", "p_detect", "p_false"):
            if not 0.0 < getattr(self, key) < 1.0:
                raise ValueError(f"SinglePedestrian.{key} must be in (0, 1), got {getattr(self, key)}")
        for key in ("walk_std", "obs_std", "ego_std", "dt"):
            if not getattr(self, key) > 0:
                raise ValueError(f"SinglePedestrian.{key} must be positive, got {getattr(self, key)}")

    # --- pure pieces shared with the inference code -------------------------------------------------

    def log_walk_kernels(self) -> tuple[jax.Array, jax.Array]:
        """(log K_x [nx, nx], log K_y [ny, ny]): the random walk factorises over the two axes."""
        return _gaussian_log_kernel(self.grid.xs, self.walk_std), _gaussian_log_kernel(self.grid.ys, self.walk_std)

    def log_transition_matrix(self) -> jax.Array:
        """[G, G] the full log transition (small grids only: the NumPyro model and tests)."""
        kx, ky = self.log_walk_kernels()
        nx, ny = self.grid.shape
        return (kx[:, None, :, None] + ky[None, :, None, :]).reshape(nx * ny, nx * ny)

    def visible_cells(self, ego: jax.Array, occluders: Any) -> jax.Array:
        """[T, G] each cell's detection probability from ``ego`` [T, 2] given ``occluders`` (leading [T]):
        bool for a geometric visibility (visible or not), float in [0, 1] for a probabilistic one."""
        points = jnp.asarray(self.grid.points, ego.dtype)
        vis = self.visibility
        return jax.vmap(lambda e, o: vis.detection_probability(vis.field(e, o), points))(ego, occluders)

    def log_initial(self, visible0: jax.Array) -> jax.Array:
        """[G] log p(s_0) from the step-0 visibility ``visible0`` [G] (uniform over hidden cells, each
        weighted by its chance of going undetected for a probabilistic visibility, or over all cells when
        nothing is hidden or ``hidden_prior`` is off)."""
        hidden = jnp.where(~visible0, 1.0, 0.0) if visible0.dtype == jnp.bool_ else 1.0 - visible0
        weight = hidden if self.hidden_prior else jnp.ones_like(visible0, float)
        weight = jnp.where(jnp.sum(weight) > 0, weight, 1.0)
        # Impossible cells get a huge finite negative log mass, not -inf: Categorical(logits=...)
        # rejects -inf under validation and -inf - -inf would turn a normaliser into NaN.
        return jnp.where(weight > 0, jnp.log(weight) - jnp.log(jnp.sum(weight)), IMPOSSIBLE)

    def flag_probability(self, visible: jax.Array) -> jax.Array:
        """[...] P(o^I = 1 | I = 1, s) for the detection probability ``visible`` [...] (bool or float):
        ``p_detect`` where detected, ``p_false`` where not, the visibility summed out for a probability."""
        if visible.dtype == jnp.bool_:
            return jnp.where(visible, self.p_detect, self.p_false)
        return self.p_false + visible * (self.p_detect - self.p_false)

    def cell_log_likelihoods(self, visible: jax.Array, flag: jax.Array, obs: jax.Array) -> jax.Array:
        """[T, 2, G] log p(o^I_t, o^ped_t | I, s_t = cell) for ``visible`` [T, G] (:meth:`visible_cells`),
        ``flag`` [T], ``obs`` [T, 2]."""
        points = jnp.asarray(self.grid.points, obs.dtype)
        on = jnp.asarray(flag, bool)[:, None, None]  # [T, 1, 1]
        p1 = self.flag_probability(visible)  # [T, G] for I = 1
        p = jnp.stack([jnp.full_like(p1, self.p_false), p1], axis=1)  # [T, 2, G]
        log_flag = jnp.where(on, jnp.log(p), jnp.log1p(-p))
        mean = jnp.where(on[..., None], points[None, None], self.padding)  # [T, 1|2, G, 2]
        log_obs = dist.Normal(mean, self.obs_std).log_prob(obs[:, None, None, :]).sum(-1)
        return log_flag + log_obs

    # --- the NumPyro model ------------------------------------------------------------------------------

    def __call__(self, inputs: PedestrianInputs, observed: bool = True, exists: jax.Array | None = None):
        """Emit under the scope ``name`` the site ``exists`` and per step t ``ego_t``, ``cell_t``
        (and ``visible_t`` for a probabilistic visibility), ``flag_t``, ``obs_t``; with ``observed=False``
        the ego, flag and observation are sampled instead of conditioned. ``exists`` (0 or 1) conditions
        the existence instead of enumerating it."""
        points = jnp.asarray(self.grid.points, inputs.ego_actions.dtype)
        log_k = self.log_transition_matrix()
        num_steps = inputs.ego_actions.shape[0]
        vis = self.visibility
        with submodel_scope(self.name):
            if exists is None:
                exists = numpyro.sample("exists", dist.Bernoulli(self.prior_exists), infer={"enumerate": "parallel"})
            else:
                exists = numpyro.sample("exists", dist.Bernoulli(self.prior_exists), obs=jnp.asarray(exists))

            ego_prev, cell_prev = inputs.ego_init, None
            # Unrolled under `markov` (only the previous cell is kept in the enumeration): this model is
            # the reference for exact enumeration and for sampling short episodes; the per-step hot path
            # is the scanned filter of navsds.inference.filtering. numpyro's scan enumeration does not
            # handle this model's first-step prior (its step-0 trace differs from the others).
            for t in markov(range(num_steps)):
                occ = jax.tree_util.tree_map(lambda x, t=t: x[t], inputs.occluders)
                ego = numpyro.sample(f"ego_{t}",
                                     dist.Normal(ego_prev + inputs.ego_actions[t] * self.dt, self.ego_std).to_event(1),
                                     obs=inputs.ego[t] if observed else None)
                visible = vis.detection_probability(vis.field(ego, occ), points)  # [G]
                logits = self.log_initial(visible) if cell_prev is None else log_k[cell_prev]
                cell = numpyro.sample(f"cell_{t}", dist.Categorical(logits=logits), infer={"enumerate": "parallel"})
                seen_here = visible[cell]
                if seen_here.dtype != jnp.bool_:
                    seen_here = numpyro.sample(f"visible_{t}", dist.Bernoulli(probs=seen_here),
                                               infer={"enumerate": "parallel"}) == 1
                seen = (exists == 1) & seen_here
                prob = jnp.where(seen, self.p_detect, self.p_false)
                flag = numpyro.sample(f"flag_{t}", dist.Bernoulli(probs=prob),
                                      obs=jnp.asarray(inputs.flag[t], points.dtype) if observed else None)
                mean = jnp.where((flag == 1)[..., None], points[cell], self.padding)
                numpyro.sample(f"obs_{t}", dist.Normal(mean, self.obs_std).to_event(1),
                               obs=inputs.obs[t] if observed else None)
                ego_prev, cell_prev = ego, cell


def inputs_from_scene(scene: Scene, agent: int, exists: bool = True, sensor: Sensor | None = None) -> PedestrianInputs:
    """The single-pedestrian observations of ``scene`` for pedestrian track ``agent``: the ego's track
    and actions (velocities that reproduce its positions exactly), every other vehicle box as an
    occluder (of the sensor's visibility, which should be the model's), and the flag / observation a
    :class:`Sensor` with one slot gives for that pedestrian alone (never seen when ``exists`` is False:
    the pedestrian is removed from the scene).

    Raises:
        ValueError: no ego track, or ``agent`` is not a pedestrian of the scene.
    """
    sensor = Sensor(num_slots=1) if sensor is None else sensor
    full = sensor_inputs(scene)
    hits = np.flatnonzero(full.pedestrian_index == agent)
    if hits.size == 0:
        raise ValueError(f"agent {agent} is not a pedestrian of scene {scene.id!r}")
    m = int(hits[0])
    one = full._replace(pedestrians=full.pedestrians[m:m + 1], pedestrian_valid=full.pedestrian_valid[m:m + 1],
                        pedestrian_index=full.pedestrian_index[m:m + 1])
    observation = jax.jit(sensor.observe)(one, jnp.array([exists]))
    ego = full.ego
    dt = scene.tracks.dt
    ego_init = ego[0] - jnp.asarray(scene.tracks.velocities[scene.tracks.ego_index, 0]) * dt
    actions = jnp.diff(jnp.concatenate([ego_init[None], ego]), axis=0) / dt
    occluders = sensor.visibility.occluders(jnp.swapaxes(full.boxes, 0, 1), jnp.swapaxes(full.box_valid, 0, 1))
    return PedestrianInputs(ego_init, actions, occluders, ego, observation.ped_flag[:, 0].astype(ego.dtype),
                            observation.ped_obs[:, 0])
