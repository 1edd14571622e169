"""The sensor as a sub-model: what the ego observes of a true scene, through a visibility model.

Per step: the other vehicles' boxes with an ``observed`` flag (valid, centre not hidden), and ``L``
padded pedestrian observation slots (the paper's ``o^ped``, ``o^I``) holding the visible pedestrians
in index order; which pedestrian fills which slot is ground truth, not observation (the association
problem). :meth:`Sensor.observe` is the pure function; calling the sensor in a NumPyro model emits
the observation sites (docs/models/occlusion.rst, "What the ego observes").
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from numpyro import handlers

from navsds.datasets.types import Scene
from navsds.models.visibility import OcclusionPolygons, Visibility, boxes_from_tracks


def scene_boxes(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """(boxes [A, T, 5] of every agent, has_box [A, T] bool: valid with positive length and width)."""
    t = scene.tracks
    boxes = boxes_from_tracks(t.positions, t.headings, t.extents)
    return boxes, t.valid & (t.extents[..., 0] > 0) & (t.extents[..., 1] > 0)


class SensorInputs(NamedTuple):
    """The true scene as arrays, split into ego, vehicles (occluders) and pedestrians.

    Attributes:
        ego: [T, 2] ego positions (metres).
        boxes: [N, T, 5] vehicle boxes (cx, cy, heading, length, width), the ego excluded.
        box_valid: [N, T] bool.
        pedestrians: [M, T, 2] pedestrian positions.
        pedestrian_valid: [M, T] bool.
        vehicle_index: [N] int, each vehicle's agent index in the scene.
        pedestrian_index: [M] int, each pedestrian's agent index in the scene.
    """

    ego: jax.Array
    boxes: jax.Array
    box_valid: jax.Array
    pedestrians: jax.Array
    pedestrian_valid: jax.Array
    vehicle_index: np.ndarray
    pedestrian_index: np.ndarray


def sensor_inputs(scene: Scene) -> SensorInputs:
    """The ego, vehicle boxes and pedestrians of ``scene``.

    Raises:
        ValueError: the scene has no ego track.
    """
    tracks = scene.tracks
    if tracks.ego_index is None:
        raise ValueError(f"scene {scene.id!r} has no ego track (tracks.ego_index is None)")
    ego, vehicles, peds = tracks.roles()
    boxes, has_box = scene_boxes(scene)
    return SensorInputs(
        ego=jnp.asarray(tracks.positions[ego]),
        boxes=jnp.asarray(boxes[vehicles]),
        box_valid=jnp.asarray(has_box[vehicles]),
        pedestrians=jnp.asarray(tracks.positions[peds]),
        pedestrian_valid=jnp.asarray(tracks.valid[peds]),
        vehicle_index=vehicles,
        pedestrian_index=peds,
    )


class SensorObservation(NamedTuple):
    """What the ego receives, and the ground truth behind it.

    Attributes:
        object_states: [N, T, 5] vehicle boxes as observed (0 where not observed).
        object_observed: [N, T] bool.
        ped_obs: [T, L, 2] pedestrian observation slots (metres; ``padding`` where the flag is 0).
        ped_flag: [T, L] bool, the paper's o^I per slot.
        pedestrian_visible: [M, T] bool, ground truth: valid, existing and not hidden.
        slot_pedestrian: [T, L] int, ground truth: the pedestrian (0..M-1) in each slot, -1 for none.
        dropped: [T] int, visible pedestrians that found no free slot.
    """

    object_states: jax.Array
    object_observed: jax.Array
    ped_obs: jax.Array
    ped_flag: jax.Array
    pedestrian_visible: jax.Array
    slot_pedestrian: jax.Array
    dropped: jax.Array


def _pack_slots(visible: jax.Array, positions: jax.Array, num_slots: int, padding: float):
    """One step: visible [M] bool, positions [M, 2] -> (obs [L, 2], flag [L], who [L], dropped)."""
    m = visible.shape[0]
    order = jnp.argsort(~visible, stable=True)  # visible pedestrians first, in index order
    take = order[:num_slots] if m >= num_slots else jnp.concatenate([order, jnp.zeros(num_slots - m, int)])
    in_range = jnp.arange(num_slots) < m
    flag = visible[take] & in_range
    obs = jnp.where(flag[:, None], positions[take], padding)
    who = jnp.where(flag, take, -1)
    return obs, flag, who, jnp.maximum(jnp.sum(visible) - num_slots, 0)


@dataclass(frozen=True)
class Sensor:
    """Ego sensor with a visibility model and ``num_slots`` pedestrian slots.

    Attributes:
        visibility: the :class:`~navsds.models.visibility.Visibility` that says what is hidden.
        num_slots: L, pedestrian observation slots per step.
        noise_std: metres, width of the Gaussian around the true state (stands in for a Dirac delta).
        p_detect: probability that a visible object is flagged observed.
        p_false: probability that a slot with nothing visible is flagged observed.
        padding: value of an unobserved slot.
        name: scope prefix of the sites.
    """

    visibility: Visibility = field(default_factory=OcclusionPolygons)
    num_slots: int = 4
    noise_std: float = 0.05
    p_detect: float = 0.99
    p_false: float = 1e-3
    padding: float = 0.0
    name: str = "sensor"

    def __post_init__(self) -> None:
        if self.num_slots < 1:
            raise ValueError(f"Sensor.num_slots must be >= 1, got {self.num_slots}")
        if not self.noise_std > 0:
            raise ValueError(f"Sensor.noise_std must be positive, got {self.noise_std}")
        for name in ("p_detect", "p_false"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise ValueError(f"Sensor.{name} must be in (0, 1), got {getattr(self, name)}")

    def observe(self, inputs: SensorInputs, exists: jax.Array | None = None) -> SensorObservation:
        """The exact observations (no noise, every visible object detected) of a true scene.

        ``exists`` [M] bool: pedestrians that exist (default all); one that does not is never seen.
        Pure and jit-able; vmapped over steps inside.
        """
        n = inputs.box_valid.shape[0]
        m = inputs.pedestrians.shape[0]
        boxes_t = jnp.swapaxes(inputs.boxes, 0, 1)  # [T, N, 5]
        valid_t = jnp.swapaxes(inputs.box_valid, 0, 1)
        peds_t = jnp.swapaxes(inputs.pedestrians, 0, 1)  # [T, M, 2]
        vis = self.visibility

        def step(ego: jax.Array, boxes: jax.Array, valid: jax.Array, peds: jax.Array):
            # a vehicle's own box does not hide its centre
            field = vis.field(ego, vis.occluders(boxes, valid))
            return vis.hidden(field, boxes[:, :2], jnp.arange(n)), vis.hidden(field, peds)

        object_hidden, ped_hidden = jax.vmap(step)(inputs.ego, boxes_t, valid_t, peds_t)  # [T, N], [T, M]
        object_observed = inputs.box_valid & ~object_hidden.T
        ped_hidden = ped_hidden.T  # [M, T]
        alive = jnp.ones(m, bool) if exists is None else jnp.asarray(exists, bool)
        visible = inputs.pedestrian_valid & ~ped_hidden & alive[:, None]
        obs, flag, who, dropped = jax.vmap(_pack_slots, in_axes=(1, 0, None, None))(
            visible, peds_t, self.num_slots, self.padding
        )
        states = jnp.where(object_observed[..., None], inputs.boxes, 0.0)
        return SensorObservation(states, object_observed, obs, flag, visible, who, dropped)

    def __call__(self, inputs: SensorInputs, exists: jax.Array | None = None,
                 observation: SensorObservation | None = None) -> SensorObservation:
        """Emit the observation sites ``object_obs`` [N, T, 5], ``ped_flag`` [T, L] and ``ped_obs``
        [T, L, 2] around the exact observation of ``inputs`` (conditioned on ``observation`` when
        given). Returns the exact observation."""
        exact = self.observe(inputs, exists)
        with handlers.scope(prefix=self.name, divider="/"):
            with handlers.mask(mask=exact.object_observed[..., None]):
                numpyro.sample("object_obs", dist.Normal(exact.object_states, self.noise_std),
                               obs=None if observation is None else observation.object_states)
            probs = jnp.where(exact.ped_flag, self.p_detect, self.p_false)
            flag = numpyro.sample("ped_flag", dist.Bernoulli(probs=probs).to_event(2),
                                  obs=None if observation is None else observation.ped_flag.astype(probs.dtype))
            mean = jnp.where(exact.ped_flag[..., None], exact.ped_obs, self.padding)
            # A flagged slot reports the state, an empty one the padding; both blurred by noise_std.
            mean = jnp.where(jnp.asarray(flag, bool)[..., None], mean, self.padding)
            numpyro.sample("ped_obs", dist.Normal(mean, self.noise_std).to_event(3),
                           obs=None if observation is None else observation.ped_obs)
        return exact
