"""Synthetic traffic scenes with known ground truth, the embedded default data set: a two-lane road
with a cross street and a crosswalk, vehicles that switch intent once, pedestrians, and pedestrians
hidden behind parked cars who may step out later (the occlusion case). Ground truth in
``Scene.extras`` (:doc:`/data`); scene ``i`` of seed ``s`` is the same whatever the number asked for."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from navsds.datasets.types import MapFeature, Scene, make_tracks

#: Intents, the discrete modes the generator switches between.
INTENTS = ("cruise", "accelerate", "brake", "stopped", "turn_left", "turn_right", "parked",
           "walk", "stand", "cross")
_I = {name: i for i, name in enumerate(INTENTS)}

# Road layout (metres, world frame).
LANE_EAST_Y = -1.75
LANE_WEST_Y = 1.75
KERB_Y = 3.5
PARKING_Y = 4.6
SIDEWALK_Y = 6.5
CROSS_STREET_X = 50.0
CROSSWALK_X = 38.0

_VEHICLE_SIZE = (4.5, 1.9, 1.6)
_PEDESTRIAN_SIZE = (0.6, 0.6, 1.75)


@dataclass(frozen=True)
class SyntheticConfig:
    """Sizes of each generated scene.

    Attributes:
        steps: time steps per scene (91 = 9.1 s at 10 Hz).
        dt: seconds per step.
        moving_vehicles: vehicles other than the ego that drive.
        parked_vehicles: cars parked at the eastbound kerb, between x = 0 and 30 m.
        pedestrians: pedestrians in the open (walking, standing, crossing).
        hidden_pedestrians: pedestrians standing behind parked cars (at most one per car).
        partial_fraction: share of moving vehicles and open pedestrians seen only over a sub-window
            of the scene (entering or leaving perception), so valid masks matter.
    """

    steps: int = 91
    dt: float = 0.1
    moving_vehicles: int = 5
    parked_vehicles: int = 3
    pedestrians: int = 4
    hidden_pedestrians: int = 2
    partial_fraction: float = 0.2

    def __post_init__(self) -> None:
        if self.steps < 2:
            raise ValueError(f"steps must be at least 2, got {self.steps}")
        if not self.dt > 0:
            raise ValueError(f"dt must be positive, got {self.dt}")
        if self.hidden_pedestrians > self.parked_vehicles:
            raise ValueError(
                f"hidden_pedestrians ({self.hidden_pedestrians}) needs as many parked vehicles "
                f"(parked_vehicles={self.parked_vehicles})"
            )
        for name in ("moving_vehicles", "parked_vehicles", "pedestrians", "hidden_pedestrians"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0")
        if not 0.0 <= self.partial_fraction <= 1.0:
            raise ValueError(f"partial_fraction must be in [0, 1], got {self.partial_fraction}")


def turn_radius(intent: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """[V] metres: left turns sweep wider (they cross the oncoming lane) than right turns."""
    left = rng.uniform(9.0, 12.0, intent.shape)
    right = rng.uniform(6.0, 8.0, intent.shape)
    return np.where(intent == _I["turn_left"], left, right)


def _drive(
    x0: np.ndarray, h0: np.ndarray, v0: np.ndarray, second: np.ndarray, switch: np.ndarray,
    radius: np.ndarray, accel_time: np.ndarray, cfg: SyntheticConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Unicycle kinematics for V vehicles that cruise, then switch once (at step ``switch``) to
    intent ``second``: accelerate for ``accel_time`` s, brake to a stop, or turn a quarter circle of
    ``radius`` m. Returns positions [V, T, 2], velocities [V, T, 2], headings [V, T], intent [V, T]."""
    v_count, t_count, dt = x0.shape[0], cfg.steps, cfg.dt
    pos, heading, speed = x0.astype(float).copy(), h0.astype(float).copy(), v0.astype(float).copy()
    intent = np.full(v_count, _I["cruise"])
    turned = np.zeros(v_count)  # yaw accumulated in the current turn, radians
    accel_left = accel_time.astype(float).copy()
    out_p = np.zeros((v_count, t_count, 2))
    out_v = np.zeros((v_count, t_count, 2))
    out_h = np.zeros((v_count, t_count))
    out_i = np.zeros((v_count, t_count), dtype=int)
    # Kinematic state is integrated step by step: braking stops at zero speed and a turn ends once a
    # quarter circle is covered, so the intent sequence depends on the state (not a closed form).
    for t in range(t_count):
        intent = np.where((t == switch) & (intent == _I["cruise"]), second, intent)
        out_p[:, t], out_h[:, t], out_i[:, t] = pos, heading, intent
        out_v[:, t] = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], -1)
        accel = np.select([intent == _I["accelerate"], intent == _I["brake"]], [1.5, -3.0], 0.0)
        yaw_rate = np.select(
            [intent == _I["turn_left"], intent == _I["turn_right"]],
            [speed / radius, -speed / radius], 0.0,
        )
        speed = np.maximum(speed + accel * dt, 0.0)
        heading = heading + yaw_rate * dt
        turned += np.abs(yaw_rate) * dt
        pos = pos + out_v[:, t] * dt
        accel_left = np.where(intent == _I["accelerate"], accel_left - dt, accel_left)
        intent = np.where((intent == _I["brake"]) & (speed <= 0.0), _I["stopped"], intent)
        intent = np.where((intent == _I["accelerate"]) & (accel_left <= 0.0), _I["cruise"], intent)
        done_turn = np.isin(intent, [_I["turn_left"], _I["turn_right"]]) & (turned >= np.pi / 2)
        intent = np.where(done_turn, _I["cruise"], intent)
    return out_p, out_v, out_h, out_i


def _walk(
    rng: np.random.Generator, start: np.ndarray, velocity: np.ndarray, first: np.ndarray,
    second: np.ndarray, second_velocity: np.ndarray, switch: np.ndarray, cfg: SyntheticConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """P pedestrians moving at ``velocity`` [P, 2] under intent ``first``, then from step ``switch``
    at ``second_velocity`` under ``second``, with a little velocity noise while moving.
    Returns positions [P, T, 2], velocities [P, T, 2], intent [P, T]."""
    t = np.arange(cfg.steps)
    after = t[None, :] >= switch[:, None]
    vel = np.where(after[..., None], second_velocity[:, None, :], velocity[:, None, :])
    moving = np.linalg.norm(vel, axis=-1, keepdims=True) > 0
    vel = vel + moving * rng.normal(0.0, 0.05, vel.shape)
    steps = np.concatenate([np.zeros_like(vel[:, :1]), vel[:, :-1] * cfg.dt], axis=1)
    positions = start[:, None, :] + np.cumsum(steps, axis=1)
    intent = np.where(after, second[:, None], first[:, None])
    return positions, vel, intent


def _window(rng: np.random.Generator, n: int, fraction: float, steps: int) -> np.ndarray:
    """[n, steps] valid masks: a random ``fraction`` of agents seen over one sub-window only."""
    valid = np.ones((n, steps), dtype=bool)
    partial = rng.random(n) < fraction
    min_len = max(2, steps // 4)
    for i in np.flatnonzero(partial):
        length = int(rng.integers(min_len, steps))
        start = int(rng.integers(0, steps - length + 1))
        valid[i] = False
        valid[i, start:start + length] = True
    return valid


def _map() -> tuple[MapFeature, ...]:
    xs = np.linspace(-100.0, 150.0, 51)
    ys = np.linspace(-60.0, 60.0, 25)

    def horizontal(y: float) -> np.ndarray:
        return np.stack([xs, np.full_like(xs, y)], -1)

    def vertical(x: float) -> np.ndarray:
        return np.stack([np.full_like(ys, x), ys], -1)

    crosswalk = np.array([[CROSSWALK_X - 1.5, -KERB_Y], [CROSSWALK_X + 1.5, -KERB_Y],
                          [CROSSWALK_X + 1.5, KERB_Y], [CROSSWALK_X - 1.5, KERB_Y]])
    return (
        MapFeature("lane", "lane_east", horizontal(LANE_EAST_Y)),
        MapFeature("lane", "lane_west", horizontal(LANE_WEST_Y)[::-1]),
        MapFeature("lane", "lane_north", vertical(CROSS_STREET_X + 1.75)),
        MapFeature("lane", "lane_south", vertical(CROSS_STREET_X - 1.75)[::-1]),
        MapFeature("road_edge", "edge_south", horizontal(-(PARKING_Y + 1.0))),
        MapFeature("road_edge", "edge_north", horizontal(PARKING_Y + 1.0)),
        MapFeature("crosswalk", "crosswalk_0", crosswalk),
    )


def generate_scene(index: int, seed: int = 0, config: SyntheticConfig | None = None) -> Scene:
    """Scene ``index`` of the synthetic set with ``seed`` (see the module docstring)."""
    cfg = SyntheticConfig() if config is None else config
    rng = np.random.default_rng([seed, index])
    steps, dt = cfg.steps, cfg.dt

    # Ego and moving vehicles share the driving model; the ego only cruises.
    n_mov = cfg.moving_vehicles
    east = rng.random(n_mov) < 0.5
    v0 = np.concatenate([[rng.uniform(7.0, 9.0)], rng.uniform(6.0, 12.0, n_mov)])
    heading_sign = np.where(east, 1.0, -1.0)
    x_free = np.where(east, rng.uniform(-60.0, 20.0, n_mov), rng.uniform(20.0, 110.0, n_mov))
    y_start = np.concatenate([[LANE_EAST_Y], np.where(east, LANE_EAST_Y, LANE_WEST_Y)])
    h0 = np.concatenate([[0.0], np.where(east, 0.0, np.pi)])
    choices = np.array([_I["accelerate"], _I["brake"], _I["turn_left"], _I["turn_right"]])
    second_mov = rng.choice(choices, n_mov)
    switch_mov = rng.integers(steps // 5, (3 * steps) // 5, n_mov)
    # A turning vehicle is placed so that its quarter circle starts at the cross street and ends in
    # the lane of the direction it turns into.
    turning = np.isin(second_mov, [_I["turn_left"], _I["turn_right"]])
    radius = turn_radius(second_mov, rng)
    exit_x = np.where(east == (second_mov == _I["turn_left"]), CROSS_STREET_X + 1.75, CROSS_STREET_X - 1.75)
    entry_x = exit_x - heading_sign * radius
    x_turn = entry_x - heading_sign * v0[1:] * switch_mov * dt
    x_start = np.concatenate([[rng.uniform(-45.0, -35.0)], np.where(turning, x_turn, x_free)])
    second = np.concatenate([[_I["cruise"]], second_mov])
    switch = np.concatenate([[steps], switch_mov])
    vp, vv, vh, vi = _drive(np.stack([x_start, y_start], -1), h0, v0, second, switch,
                            np.concatenate([[1.0], radius]), rng.uniform(2.0, 3.5, 1 + n_mov), cfg)
    v_valid = np.concatenate([np.ones((1, steps), bool), _window(rng, n_mov, cfg.partial_fraction, steps)])

    # Parked cars along the eastbound kerb, spaced so hidden pedestrians fit between them.
    n_park = cfg.parked_vehicles
    park_x = np.sort(rng.uniform(0.0, 30.0, n_park)) + 7.0 * np.arange(n_park)
    pp = np.broadcast_to(np.stack([park_x, np.full(n_park, -PARKING_Y)], -1)[:, None], (n_park, steps, 2))

    # Pedestrians in the open: walking along a sidewalk, standing, or crossing at the crosswalk.
    n_ped = cfg.pedestrians
    kind = rng.integers(0, 3, n_ped)  # 0 walk, 1 stand, 2 cross
    side = np.where(rng.random(n_ped) < 0.5, -1.0, 1.0)
    speed = rng.uniform(1.0, 1.6, n_ped)
    direction = np.where(rng.random(n_ped) < 0.5, -1.0, 1.0)
    start_x = np.where(kind == 2, CROSSWALK_X + rng.uniform(-1.0, 1.0, n_ped), rng.uniform(-40.0, 80.0, n_ped))
    start = np.stack([start_x, side * SIDEWALK_Y], -1)
    walk_v = np.stack([direction * speed, np.zeros(n_ped)], -1)
    cross_v = np.stack([np.zeros(n_ped), -side * speed], -1)
    first_v = np.where((kind == 0)[:, None], walk_v, 0.0)
    second_v = np.select([(kind == 0)[:, None], (kind == 2)[:, None]], [walk_v, cross_v], 0.0)
    first_i = np.where(kind == 0, _I["walk"], _I["stand"])
    second_i = np.select([kind == 0, kind == 2], [_I["walk"], _I["cross"]], _I["stand"])
    ped_switch = np.where(kind == 2, rng.integers(steps // 5, steps // 2, n_ped), steps)
    qp, qv, qi = _walk(rng, start, first_v, first_i, second_i, second_v, ped_switch, cfg)
    q_valid = _window(rng, n_ped, cfg.partial_fraction, steps)

    # Hidden pedestrians stand in the gap just ahead of a parked car, in the parking lane: from an
    # ego approaching from the west that spot lies in the car's shadow (a spot on the sidewalk behind
    # the car would not be: the sight line passes south of the car at this shallow angle). Some
    # step out northward into the road later.
    n_hid = cfg.hidden_pedestrians
    occluder = rng.choice(n_park, n_hid, replace=False) if n_hid else np.zeros(0, int)
    gap = _VEHICLE_SIZE[0] / 2 * 1.1 + rng.uniform(0.6, 1.0, n_hid)
    hid_start = np.stack([park_x[occluder] + gap, -PARKING_Y + rng.uniform(-0.3, 0.3, n_hid)], -1)
    steps_out = rng.random(n_hid) < 0.6
    out_switch = np.where(steps_out, rng.integers(steps // 3, (4 * steps) // 5, n_hid), steps)
    out_v = np.stack([np.zeros(n_hid), rng.uniform(1.0, 1.5, n_hid)], -1)
    hp, hv, hi = _walk(rng, hid_start, np.zeros((n_hid, 2)), np.full(n_hid, _I["stand"]),
                       np.where(steps_out, _I["cross"], _I["stand"]), out_v, out_switch, cfg)

    n_veh = 1 + n_mov + n_park
    positions = np.concatenate([vp, pp, qp, hp])
    velocities = np.concatenate([vv, np.zeros((n_park, steps, 2)), qv, hv])
    ped_heading = np.arctan2(np.concatenate([qv, hv])[..., 1], np.concatenate([qv, hv])[..., 0])
    ped_still = np.linalg.norm(np.concatenate([qv, hv]), axis=-1) == 0
    ped_heading = np.where(ped_still, np.concatenate([-side * np.pi / 2, np.full(n_hid, np.pi / 2)])[:, None],
                           ped_heading)
    headings = np.concatenate([vh, np.zeros((n_park, steps)), ped_heading])
    valid = np.concatenate([v_valid, np.ones((n_park, steps), bool), q_valid, np.ones((n_hid, steps), bool)])
    a = positions.shape[0]
    sizes = np.array([_VEHICLE_SIZE] * n_veh + [_PEDESTRIAN_SIZE] * (n_ped + n_hid), dtype=float)
    sizes = sizes * rng.uniform(0.9, 1.1, (a, 1))
    intent = np.concatenate([vi, np.full((n_park, steps), _I["parked"]), qi, hi])
    types = ["vehicle"] * n_veh + ["pedestrian"] * (n_ped + n_hid)
    ids = (["ego"] + [f"vehicle_{i}" for i in range(n_mov)] + [f"parked_{i}" for i in range(n_park)]
           + [f"pedestrian_{i}" for i in range(n_ped)] + [f"hidden_{i}" for i in range(n_hid)])
    predict = np.zeros(a, dtype=bool)
    predict[1:1 + n_mov] = True
    predict[n_veh:n_veh + n_ped] = True
    occluder_of = np.full(a, -1)
    occluder_of[n_veh + n_ped:] = 1 + n_mov + occluder
    parked = np.zeros(a, dtype=bool)
    parked[1 + n_mov:n_veh] = True
    tracks = make_tracks(
        source=f"synthetic(seed={seed})", record=index, positions=positions, valid=valid, types=types,
        ids=ids, dt=dt, velocities=velocities, headings=headings, extents=sizes, ego_index=0, predict=predict,
    )
    return Scene(
        id=f"synthetic-{seed}-{index:04d}",
        tracks=tracks,
        map_features=_map(),
        source=f"synthetic(seed={seed})",
        current_index=None,
        extras={"intent": np.where(valid, intent, -1), "occluder": occluder_of, "parked": parked},
    )


def generate_scenes(num_scenes: int = 8, seed: int = 0, config: SyntheticConfig | None = None) -> list[Scene]:
    """The first ``num_scenes`` scenes of the synthetic set with ``seed``."""
    if num_scenes < 1:
        raise ValueError(f"num_scenes must be >= 1, got {num_scenes}")
    return [generate_scene(i, seed, config) for i in range(num_scenes)]
