"""The complete scene model (the paper's eq. 6): ego, N observed objects, M possibly hidden
pedestrians (existence and state), L observation slots.

:class:`SceneModel` composes sub-models, each a frozen dataclass whose sites nest under its name
(:func:`~navsds.models.submodel.submodel_scope`): :class:`EgoMotion`, :class:`ObservedObjects` and the
pedestrian slots (:class:`~navsds.models.association.PedestrianSlots`, with their dynamics,
visibility and association). :meth:`SceneModel.episode` is the whole episode as one NumPyro program;
``SceneModel.__call__`` is one step given the step's slot prior, the model the slot filter and
its CAVI guide solve (:mod:`navsds.inference.slot_filter`). Both build a step with the same code.
:func:`scene_inputs` turns a :class:`~navsds.datasets.types.Scene` into :class:`SceneInputs` through
the :class:`~navsds.models.sensor.Sensor`. Equations and sites: ``docs/models/occlusion.rst``.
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
from navsds.models.association import PedestrianSlots, SlotPrior
from navsds.models.sensor import Sensor, sensor_inputs
from navsds.models.submodel import submodel_scope
from navsds.models.visibility import Visibility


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
class EgoMotion:
    """The ego's motion from its own actions: ``e_t ~ N(e_{t-1} + u_t dt, std^2 I)``.

    Attributes:
        std: metres, the motion noise per step.
        dt: seconds per step.
        name: the scope of its site ``position`` [2] (metres).
    """

    std: float = 0.05
    dt: float = 0.1
    name: str = "ego"

    def __post_init__(self) -> None:
        for key in ("std", "dt"):
            if not getattr(self, key) > 0:
                raise ValueError(f"EgoMotion.{key} must be positive, got {getattr(self, key)}")

    def distribution(self, previous: jax.Array, action: jax.Array) -> dist.Distribution:
        """The position [2] after ``previous`` [2] (metres) and the velocity command ``action`` [2] (m/s)."""
        return dist.Normal(previous + action * self.dt, self.std).to_event(1)

    def log_density(self, previous: jax.Array, action: jax.Array, ego: jax.Array) -> jax.Array:
        """log p(ego | previous, action), a scalar."""
        return self.distribution(previous, action).log_prob(ego)

    def __call__(self, previous: jax.Array, action: jax.Array, ego: jax.Array | None = None) -> jax.Array:
        """Emit ``{name}/position`` (observed as ``ego`` [2] when given); returns its value."""
        with submodel_scope(self.name):
            return numpyro.sample("position", self.distribution(previous, action), obs=ego)


@dataclass(frozen=True)
class ObservedObjects:
    """The N tracked objects (vehicle boxes ``[cx, cy, heading, length, width]``) as noisy identity
    observations ``o_n ~ N(x_n, std^2)``, masked where a row holds no box. Their true boxes are taken
    to be the observed ones (the Dirac limit of the narrow identity observation), so the site's density
    is a constant of the pedestrians and the visibility is built from the observed boxes.

    Attributes:
        std: metres (and radians), the width of the identity observation.
        name: the scope of its site ``boxes`` [N, 5].
    """

    std: float = 0.05
    name: str = "objects"

    def __post_init__(self) -> None:
        if not self.std > 0:
            raise ValueError(f"ObservedObjects.std must be positive, got {self.std}")

    def distribution(self, boxes: jax.Array, observed: jax.Array) -> dist.Distribution:
        """The observations of the true ``boxes`` [N, 5], rows ``observed`` [N] only."""
        return dist.Normal(boxes, self.std).mask(observed[:, None]).to_event(2)

    def log_density(self, boxes: jax.Array, observed: jax.Array) -> jax.Array:
        """log p(o = boxes | boxes), a scalar: the observed rows' identity terms."""
        obj = dist.Normal(boxes, self.std).log_prob(boxes)
        return jnp.sum(jnp.where(observed[:, None], obj, 0.0))

    def __call__(self, boxes: jax.Array, observed: jax.Array, obs: jax.Array | None = None) -> jax.Array:
        """Emit ``{name}/boxes`` (observed as ``obs`` [N, 5] when given); returns its value."""
        with submodel_scope(self.name):
            return numpyro.sample("boxes", self.distribution(boxes, observed), obs=obs)


@dataclass(frozen=True)
class SceneModel:
    """Ego + N observed objects + M pedestrian slots + L observation slots (module docstring).

    Attributes:
        pedestrians: the pedestrian slots, with their ``dynamics=``, ``visibility=`` and ``association=``.
        num_objects: N, observed objects (occluders) per step; M = N * slots_per_region.
        ego: the ego's motion (:class:`EgoMotion`).
        objects: the objects' observations (:class:`ObservedObjects`).
        name: the scope of every site.
    """

    pedestrians: PedestrianSlots = field(default_factory=PedestrianSlots)
    num_objects: int = 30
    ego: EgoMotion = field(default_factory=EgoMotion)
    objects: ObservedObjects = field(default_factory=ObservedObjects)
    name: str = "scene"

    def __post_init__(self) -> None:
        if self.num_objects < 1:
            raise ValueError(f"SceneModel.num_objects must be >= 1, got {self.num_objects}")

    @property
    def visibility(self) -> Visibility:
        return self.pedestrians.visibility

    @property
    def num_slots(self) -> int:
        """M."""
        return self.num_objects * self.pedestrians.slots_per_region

    @property
    def num_obs_slots(self) -> int:
        """L."""
        return self.pedestrians.association.obs_slots(self.num_slots)

    def occluders(self, inputs: StepInputs) -> Any:
        """The visibility's occluders of the step's boxes (the rows that hold one)."""
        return self.visibility.occluders(inputs.boxes, inputs.box_observed)

    def visibility_field(self, inputs: StepInputs) -> Any:
        """The step's visibility field, seen from the observed ego."""
        return self.visibility.field(inputs.ego, self.occluders(inputs))

    def initial_prior(self, inputs: StepInputs) -> SlotPrior:
        """The t = 0 slot prior from the visibility regions of ``inputs`` (step 0)."""
        return self.pedestrians.initial_prior(self.visibility.regions(inputs.ego, self.occluders(inputs)))

    def constant_log_density(self, inputs: StepInputs) -> jax.Array:
        """log p(ego_t | ego_{t-1}, u_t) + log p(objects_t): the terms that do not involve the pedestrians."""
        return self.ego.log_density(inputs.ego_prev, inputs.action, inputs.ego) + self.objects.log_density(
            inputs.boxes, inputs.box_observed
        )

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

    def _ego_and_objects(
        self, previous: jax.Array, action: jax.Array, ego: jax.Array | None, boxes: jax.Array, observed: jax.Array,
        observe_boxes: bool,
    ) -> tuple[jax.Array, Any]:
        """A step's ego and object sites, then the visibility field from the ego they give (the observed
        one, or the sampled one when ``ego`` is None). One definition for the step and the episode."""
        ego = self.ego(previous, action, ego)
        self.objects(boxes, observed, boxes if observe_boxes else None)
        return ego, self.visibility.field(ego, self.visibility.occluders(boxes, observed))

    def __call__(self, inputs: StepInputs, prior: SlotPrior, observed: bool = True) -> None:
        """One step given its slot prior (the filtered belief, predicted): the model the slot filter's
        CAVI solves. ``observed=False`` samples the ego, objects, flags and positions."""
        with submodel_scope(self.name):
            ego, field_ = self._ego_and_objects(
                inputs.ego_prev, inputs.action, inputs.ego if observed else None, inputs.boxes,
                inputs.box_observed, observed,
            )
            self.pedestrians(
                prior, field_, ego, inputs.boxes, inputs.box_observed,
                inputs.flag if observed else None, inputs.obs if observed else None,
            )

    def episode(self, inputs: SceneInputs, observed: bool = True) -> None:
        """The whole episode of T steps as one program (eq. 6).

        The ego follows its actions from ``inputs.ego_init``; the objects are the rows of
        ``inputs.boxes`` / ``box_observed`` (given, their observations emitted); existence is drawn once
        (``{name}/{slots}/exists_m``, with the prior of the step-0 regions); the states start in the
        slots' Gaussian sum of those regions (``{name}/t0/{slots}/component_m``, ...) and follow the slot
        dynamics' ``transition`` (``{name}/t{t}/{slots}/state_m``); every step's observations follow the PDA
        (``{name}/t{t}/{slots}/{pda}/...``). Time is unrolled under ``numpyro.contrib.funsor.markov``
        (numpyro 0.22's enumeration is wrong for enumerated sites inside ``scan``); the first step's
        component is drawn before the loop, as every later state depends on it.

        ``observed=False`` samples the ego, the object observations, the flags and reports (``inputs.ego``,
        ``flag`` and ``obs`` are then not read), e.g. under ``numpyro.infer.Predictive``.
        """
        slots = self.pedestrians
        t_count = inputs.ego_actions.shape[0]

        def step(t: int, previous: jax.Array) -> tuple[jax.Array, Any]:
            return self._ego_and_objects(
                previous, inputs.ego_actions[t], inputs.ego[t] if observed else None, inputs.boxes[t],
                inputs.box_observed[t], observed,
            )

        def reports(t: int) -> tuple[jax.Array | None, jax.Array | None]:
            return (inputs.flag[t], inputs.obs[t]) if observed else (None, None)

        with submodel_scope(self.name):
            with submodel_scope("t0"):
                ego, field_ = step(0, inputs.ego_init)
            regions = self.visibility.regions(ego, self.visibility.occluders(inputs.boxes[0], inputs.box_observed[0]))
            prior = slots.initial_prior(regions)
            with submodel_scope(slots.name):
                exists = slots.existence(prior.logit_exists)
            with submodel_scope("t0"), submodel_scope(slots.name):
                comps = slots.components(prior, inputs.boxes[0], inputs.box_observed[0])
                states = slots.component_states(comps, full_state=True)
                slots.observe(exists, [s[..., :2] for s in states], field_, ego, *reports(0))
            for t in markov(range(1, t_count)):
                with submodel_scope(f"t{t}"):
                    ego, field_ = step(t, ego)
                    with submodel_scope(slots.name):
                        states = [
                            numpyro.sample(f"state_{j}", slots.dynamics.transition(s)) for j, s in enumerate(states)
                        ]
                        slots.observe(exists, [s[..., :2] for s in states], field_, ego, *reports(t))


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
