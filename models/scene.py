"""The complete scene model, one time step at a time: ego, N observed objects, M possibly hidden
pedestrians (existence and state), L observation slots.

Per step t (all sites prefixed by hand, no ``scope``: see the note on enumeration below):

- ego ``e_t ~ N(e_{t-1} + u_t dt, ego_std^2 I)`` from its own actions ``u_t`` (``{name}/ego``);
- the N closest observed objects (vehicle boxes ``[cx, cy, heading, length, width]``) as noisy
  identity observations ``o^obj_n ~ N(x_n, object_std^2)``, masked where not observed
  (``{name}/objects``). Their true boxes are taken to be the observed ones (the Dirac limit of the
  narrow identity observation), so the site's density is a constant and the occlusion polygons are
  built from the observed boxes. "Observed" is the tracker's view: :func:`scene_inputs` includes a
  vehicle that is hidden now but was seen within ``coast_seconds``, at its coasted box
  (:func:`coast_boxes`; ``SceneTruth.object_coasted`` marks those rows);
- the pedestrian slots and their observations, :class:`~navsds.models.association.PedestrianSlots`
  (its dynamics, visibility and association sub-models are arguments), given the step's prior
  :class:`~navsds.models.association.SlotPrior`: the polygon prior at t = 0, the filtered belief
  propagated by the dynamics afterwards (:mod:`navsds.inference.slot_filter`).

Enumeration is per step (the existence, component and association sites carry
``infer={"enumerate": "parallel"}``; use ``TraceEnum_ELBO(max_plate_nesting=1)``). There is no
``scan`` over time: numpyro 0.22's TraceEnum_ELBO returns wrong values for enumerated sites inside
``scan`` (and inside ``scope`` + ``scan``), while per-step models are exact.

:func:`scene_inputs` turns a :class:`~navsds.datasets.types.Scene` into :class:`SceneInputs` with the
:class:`~navsds.models.sensor.Sensor`: the observation slots carry the pedestrians the ego had *not*
seen at step 0 (a pedestrian seen at step 0 is a tracked object, not evidence about hidden ones).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist

from navsds.datasets.types import Scene
from navsds.models.association import PedestrianSlots, SlotPrior
from navsds.models.sensor import Sensor, sensor_inputs
from navsds.models.visibility import OcclusionPolygons, Polygons, occlusion_polygons


class StepInputs(NamedTuple):
    """What the model conditions on at one step.

    Attributes:
        ego_prev: [2] ego position at the previous step (metres).
        action: [2] ego velocity command (m/s).
        ego: [2] observed ego position.
        boxes: [N, 5] object boxes the tracker holds: observed now, or coasted while hidden
            (:func:`scene_inputs`); padding elsewhere.
        box_observed: [N] bool, the row holds a box (observed or coasted).
        flag: [L] o^I (0/1).
        obs: [L, 2] o^ped (metres; padding where the flag is 0).
    """

    ego_prev: jax.Array
    action: jax.Array
    ego: jax.Array
    boxes: jax.Array
    box_observed: jax.Array
    flag: jax.Array
    obs: jax.Array


class SceneInputs(NamedTuple):
    """:class:`StepInputs` over T steps: ``ego_init`` [2], ``ego_actions`` [T, 2], ``ego`` [T, 2],
    ``boxes`` [T, N, 5], ``box_observed`` [T, N], ``flag`` [T, L], ``obs`` [T, L, 2]."""

    ego_init: jax.Array
    ego_actions: jax.Array
    ego: jax.Array
    boxes: jax.Array
    box_observed: jax.Array
    flag: jax.Array
    obs: jax.Array

    def steps(self) -> StepInputs:
        """All steps as one :class:`StepInputs` with a leading [T] (for ``lax.scan``)."""
        prev = jnp.concatenate([self.ego_init[None], self.ego[:-1]])
        return StepInputs(prev, self.ego_actions, self.ego, self.boxes, self.box_observed, self.flag, self.obs)

    def step(self, t: int) -> StepInputs:
        """Step ``t``."""
        return jax.tree_util.tree_map(lambda x: x[t], self.steps())


class SceneTruth(NamedTuple):
    """Ground truth behind :func:`scene_inputs`.

    Attributes:
        slot_agent: [T, L] int, the scene agent in each observation slot, -1 for none.
        pedestrian_index: [P] int, the scene's pedestrians.
        new: [P] bool, not seen at step 0 (the candidates for the hidden slots).
        visible: [P, T] bool, reported in a slot's observation model: new, existing, valid, visible.
        object_index: [T, N] int, the scene agent behind each object row, -1 for padding.
        object_coasted: [T, N] bool, the row's vehicle is hidden at that step and its box is the
            coasted one (:func:`coast_boxes`), not an observation.
    """

    slot_agent: np.ndarray
    pedestrian_index: np.ndarray
    new: np.ndarray
    visible: np.ndarray
    object_index: np.ndarray
    object_coasted: np.ndarray

    def reveal_steps(self) -> dict[int, int]:
        """Scene agent index -> the first step it is reported, for every pedestrian that is reported
        at all (only those not seen at step 0 ever are): the step a hidden pedestrian is revealed."""
        steps, slots = np.nonzero(self.slot_agent >= 0)  # row-major: steps ascending
        first: dict[int, int] = {}
        for t, agent in zip(steps, self.slot_agent[steps, slots], strict=True):
            first.setdefault(int(agent), int(t))
        return first


@dataclass(frozen=True)
class SceneModel:
    """Ego + N observed objects + M pedestrian slots + L observation slots, per step (module docstring).

    Attributes:
        pedestrians: the pedestrian slots, with their ``dynamics=``, ``visibility=`` and ``association=``.
        num_objects: N, observed objects (occluders) per step; M = N * slots_per_region.
        ego_std: metres, ego dynamics noise per step.
        object_std: metres (and radians), width of the objects' identity observation.
        dt: seconds per step.
        name: site-name prefix of the ego and object sites.
    """

    pedestrians: PedestrianSlots = field(default_factory=PedestrianSlots)
    num_objects: int = 30
    ego_std: float = 0.05
    object_std: float = 0.05
    dt: float = 0.1
    name: str = "scene"

    def __post_init__(self) -> None:
        if self.num_objects < 1:
            raise ValueError(f"SceneModel.num_objects must be >= 1, got {self.num_objects}")
        for key in ("ego_std", "object_std", "dt"):
            if not getattr(self, key) > 0:
                raise ValueError(f"SceneModel.{key} must be positive, got {getattr(self, key)}")

    @property
    def visibility(self) -> OcclusionPolygons:
        return self.pedestrians.visibility

    @property
    def num_slots(self) -> int:
        """M."""
        return self.num_objects * self.pedestrians.slots_per_region

    @property
    def num_obs_slots(self) -> int:
        """L."""
        return self.pedestrians.association.obs_slots(self.num_slots)

    def polygons(self, inputs: StepInputs) -> Polygons:
        """[N] occlusion polygons of the step's observed boxes, seen from the observed ego."""
        return occlusion_polygons(inputs.ego, inputs.boxes, inputs.box_observed, self.visibility.reach)

    def initial_prior(self, inputs: StepInputs) -> SlotPrior:
        """The t = 0 slot prior from the polygons of ``inputs`` (step 0)."""
        return self.pedestrians.initial_prior(self.polygons(inputs))

    def constant_log_density(self, inputs: StepInputs) -> jax.Array:
        """log p(ego_t | ego_{t-1}, u_t) + log p(objects_t): the terms that do not involve the pedestrians."""
        ego = dist.Normal(inputs.ego_prev + inputs.action * self.dt, self.ego_std).log_prob(inputs.ego).sum()
        obj = dist.Normal(inputs.boxes, self.object_std).log_prob(inputs.boxes)
        return ego + jnp.sum(jnp.where(inputs.box_observed[:, None], obj, 0.0))

    def check_inputs(self, inputs: StepInputs | SceneInputs) -> None:
        """Clear errors for wrong sizes (N, L) or non-finite values, before anything is compiled."""
        n, l_slots = inputs.boxes.shape[-2], inputs.flag.shape[-1]
        if n != self.num_objects:
            raise ValueError(f"inputs have {n} object rows, the model expects num_objects={self.num_objects}")
        if l_slots != self.num_obs_slots:
            raise ValueError(f"inputs have {l_slots} observation slots, the model expects L={self.num_obs_slots}")
        if inputs.obs.shape[-2:] != (l_slots, 2) or inputs.boxes.shape[-1] != 5:
            raise ValueError(f"inputs.obs {inputs.obs.shape} / boxes {inputs.boxes.shape}: wrong trailing shape")
        for name, arr in zip(inputs._fields, inputs, strict=True):
            if not bool(jnp.all(jnp.isfinite(jnp.asarray(arr, float)))):
                raise ValueError(f"{type(inputs).__name__}.{name} has a non-finite value")

    def __call__(self, inputs: StepInputs, prior: SlotPrior, observed: bool = True) -> None:
        """The per-step NumPyro model; ``observed=False`` samples the ego, objects, flags and positions."""
        name = self.name
        mean = inputs.ego_prev + inputs.action * self.dt
        ego = numpyro.sample(
            f"{name}/ego", dist.Normal(mean, self.ego_std).to_event(1), obs=inputs.ego if observed else None
        )
        numpyro.sample(
            f"{name}/objects",
            dist.Normal(inputs.boxes, self.object_std).mask(inputs.box_observed[:, None]).to_event(2),
            obs=inputs.boxes if observed else None,
        )
        polygons = occlusion_polygons(ego, inputs.boxes, inputs.box_observed, self.visibility.reach)
        self.pedestrians(
            prior,
            polygons,
            ego,
            inputs.boxes,
            inputs.box_observed,
            inputs.flag if observed else None,
            inputs.obs if observed else None,
        )


# --------------------------------------------------------------------------------------------------
# From a Scene


def _closest_objects(ego: np.ndarray, boxes: np.ndarray, observed: np.ndarray, n: int):
    """Per step the ``n`` observed boxes closest to the ego: (boxes [T, n, 5], observed [T, n], rows [T, n])."""
    t_count = ego.shape[0]
    if boxes.shape[0] == 0:
        return np.zeros((t_count, n, 5)), np.zeros((t_count, n), bool), np.full((t_count, n), -1)
    d = np.linalg.norm(boxes[..., :2] - ego[None], axis=-1)  # [V, T]
    d = np.where(observed, d, np.inf)
    order = np.argsort(d, axis=0, kind="stable")[:n].T  # [T, <=n]
    k = order.shape[1]
    sel_obs = np.take_along_axis(observed.T, order, 1)
    sel_boxes = boxes.transpose(1, 0, 2)[np.arange(t_count)[:, None], order]
    rows = np.where(sel_obs, order, -1)
    pad = n - k
    sel_boxes = np.concatenate([np.where(sel_obs[..., None], sel_boxes, 0.0), np.zeros((t_count, pad, 5))], 1)
    return (
        sel_boxes,
        np.concatenate([sel_obs, np.zeros((t_count, pad), bool)], 1),
        np.concatenate([rows, np.full((t_count, pad), -1)], 1),
    )


def coast_boxes(
    boxes: np.ndarray, observed: np.ndarray, velocities: np.ndarray, dt: float, coast_seconds: float
) -> tuple[np.ndarray, np.ndarray]:
    """What a tracker knows of each vehicle: its observed box, or, while it is hidden, its last observed
    box moved on at its last observed velocity for at most ``coast_seconds`` (a coasted track).

    Why: an occluder that is itself hidden (a parked car behind a passing one) still casts its shadow.
    Without memory the visibility model would see its shadow vanish, take the pedestrians in it for
    visible and, seeing none of them, conclude they are not there.

    Args:
        boxes: [V, T, 5] vehicle boxes (only the observed ones are read).
        observed: [V, T] bool.
        velocities: [V, T, 2] m/s (only those at observed steps are read; non-finite ones count as 0).
        dt: seconds per step.
        coast_seconds: longest a hidden vehicle is kept (0: no memory).

    Returns:
        boxes [V, T, 5] (observed or coasted; the input where neither) and known [V, T] bool.
    """
    if coast_seconds < 0:
        raise ValueError(f"coast_seconds must be >= 0, got {coast_seconds}")
    v_count, t_count = observed.shape
    steps = np.arange(t_count)
    last = np.maximum.accumulate(np.where(observed, steps, -1), axis=1)  # [V, T] last observed step
    age = steps[None] - last
    coasted = (last >= 0) & ~observed & (age * dt <= coast_seconds + 1e-9)
    at = np.maximum(last, 0)
    rows = np.arange(v_count)[:, None]
    held = boxes[rows, at].copy()
    vel = velocities[rows, at]
    held[..., :2] += np.where(np.isfinite(vel), vel, 0.0) * (age * dt)[..., None]
    return np.where(coasted[..., None], held, boxes), observed | coasted


def scene_inputs(
    scene: Scene, model: SceneModel, exists: np.ndarray | None = None, coast_seconds: float = 5.0
) -> tuple[SceneInputs, SceneTruth]:
    """The model's observations of ``scene``: the ego's track and actions (velocities that reproduce
    its positions exactly), the N closest known vehicle boxes per step (observed, or hidden and
    coasted for at most ``coast_seconds``: :func:`coast_boxes`), and the L observation slots a
    :class:`~navsds.models.sensor.Sensor` (the model's visibility, exact reports) fills with the
    visible pedestrians that were not seen at step 0.

    ``exists`` [P] bool (the scene's pedestrians, in :meth:`~navsds.datasets.types.AgentTracks.roles` order): the ones
    that exist (default all); a removed pedestrian is never observed.

    Raises:
        ValueError: no ego track.
    """
    assoc = model.pedestrians.association
    num_obs = model.num_obs_slots
    sensor = Sensor(visibility=model.visibility, num_slots=num_obs, padding=assoc.padding)
    full = sensor_inputs(scene)
    p = full.pedestrians.shape[0]
    alive = np.ones(p, bool) if exists is None else np.asarray(exists, bool)
    observe = jax.jit(sensor.observe)
    first = observe(full, jnp.asarray(alive))
    new = ~np.asarray(first.pedestrian_visible[:, 0])
    seen = observe(full, jnp.asarray(alive & new))
    ego = np.asarray(full.ego)
    dt = scene.tracks.dt
    known_boxes, known = coast_boxes(
        np.asarray(full.boxes), np.asarray(seen.object_observed),
        scene.tracks.velocities[full.vehicle_index], dt, coast_seconds,
    )
    boxes, observed, rows = _closest_objects(ego, known_boxes, known, model.num_objects)
    ego_init = ego[0] - scene.tracks.velocities[scene.tracks.ego_index, 0] * dt
    actions = np.diff(np.concatenate([ego_init[None], ego]), axis=0) / dt
    who = np.asarray(seen.slot_pedestrian)
    slot_agent = np.where(who >= 0, full.pedestrian_index[np.maximum(who, 0)], -1)
    object_index = np.where(rows >= 0, full.vehicle_index[np.maximum(rows, 0)], -1)
    inputs = SceneInputs(
        jnp.asarray(ego_init),
        jnp.asarray(actions),
        jnp.asarray(ego),
        jnp.asarray(boxes),
        jnp.asarray(observed),
        jnp.asarray(seen.ped_flag, ego.dtype),
        seen.ped_obs,
    )
    now = np.asarray(seen.object_observed)[np.maximum(rows, 0), np.arange(len(ego))[:, None]]
    coasted = (rows >= 0) & ~now
    truth = SceneTruth(
        slot_agent, full.pedestrian_index, new, np.asarray(seen.pedestrian_visible), object_index, coasted
    )
    return inputs, truth
