"""Online slot filtering on scenes with known truth: existence falls where a hidden region is revealed
empty, a slot commits (P ~ 1, a tight belief) when a pedestrian steps out, two pedestrians appearing
together take two slots; the scanned run is the step-by-step online loop. As assumed-density filtering
of the episode program: its evidence is the program's exact evidence where every step leaves a
Gaussian, and misses it by a pinned gap where a step does not."""

import itertools
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
import pytest
from numpyro.contrib.funsor import enum, log_density

from navsds.datasets.synthetic import generate_scene
from navsds.datasets.types import Scene, make_tracks
from navsds.inference.slot_filter import SlotFilter
from navsds.models.association import PDA, PedestrianSlots
from navsds.models.scene import EgoMotion, SceneInputs, SceneModel, scene_inputs

# the synthetic scenes have 8 vehicles besides the ego: 16 slots, 16 observation slots
MODEL = SceneModel(PedestrianSlots(), num_objects=8)


def two_pedestrians(steps: int = 91, dt: float = 0.1) -> Scene:
    """The ego drives east past one parked car; one pedestrian stands just ahead of it and steps out
    at step 40, another stands further into its shadow; the ego first sees both at step 45."""
    t = np.arange(steps) * dt
    ego = np.stack([-30 + 8 * t, np.full(steps, -1.75)], -1)
    car = np.broadcast_to([10.0, -4.6], (steps, 2))
    out = np.clip(np.arange(steps) - 40, 0, None)[:, None] * dt * np.array([0.0, 1.3])
    peds = np.stack([np.array([13.0, -4.5]) + out, np.broadcast_to([22.0, -6.3], (steps, 2))])
    positions = np.concatenate([ego[None], car[None], peds])
    extents = np.array([[4.5, 1.9, 1.6], [4.5, 1.9, 1.6], [0.6, 0.6, 1.7], [0.6, 0.6, 1.7]])
    tracks = make_tracks(
        source="test",
        record=0,
        positions=positions,
        valid=np.ones((4, steps), bool),
        types=["vehicle", "vehicle", "pedestrian", "pedestrian"],
        ids=["ego", "car", "a", "b"],
        dt=dt,
        velocities=np.gradient(positions, dt, axis=1),
        headings=np.zeros((4, steps)),
        extents=extents,
        ego_index=0,
    )
    return Scene(id="two-pedestrians", tracks=tracks)


@pytest.fixture(scope="module")
def run():
    return jax.jit(SlotFilter(MODEL).run)  # every scene here has the same sizes: one compile


def _filtered(run, scene, exists=None):
    inputs, truth = scene_inputs(scene, MODEL, exists)
    return inputs, truth, jax.tree_util.tree_map(np.asarray, run(inputs))


def _region_slots(truth, agent):
    """The two slots fitted to the shadow of ``agent``'s box at step 0."""
    row = int(np.flatnonzero(truth.object_index[0] == agent)[0])
    return [2 * row, 2 * row + 1]


def test_existence_falls_where_the_hidden_region_is_revealed_empty(run):
    # scene 1: pedestrian 14 would stand ahead of the parked car 6; here it is removed
    scene = generate_scene(1, 0)
    peds = scene.tracks.roles()[2]
    _, truth, out = _filtered(run, scene, peds != 14)
    slots = _region_slots(truth, scene.extras["occluder"][14])
    p = out.p_exists[:, slots]
    assert np.all((p[0] > 0.4) & (p[0] <= 0.5))
    assert np.all(np.diff(p, axis=0) <= 1e-9)  # nothing is ever seen there: existence only falls
    assert p[-1].max() < 0.01
    assert np.all(p[40] - p[-1] > 0.3)  # most of the drop comes as the ego passes and the shadow sweeps
    assert out.p_exists.shape == (91, 16) and out.cov.shape == (91, 16, 2, 2) and out.elbo.shape == (91,)
    assert np.isfinite(out.elbo).all() and out.iterations.max() < 50


def test_a_slot_commits_with_a_tight_belief_when_the_pedestrian_steps_out(run):
    # scene 0: pedestrian 14, hidden ahead of the parked car 6, steps out into the road from step 43
    scene = generate_scene(0, 0)
    _, truth, out = _filtered(run, scene)
    seen = np.flatnonzero((truth.slot_agent == 14).any(1))
    first = seen[0]
    slots = _region_slots(truth, scene.extras["occluder"][14])
    assert out.p_exists[first - 1, slots].max() < 0.5  # unsure while hidden
    slot = slots[int(np.argmax(out.p_exists[first, slots]))]
    assert out.p_exists[first, slot] > 0.99 and out.p_exists[first:, slot].min() > 0.99
    rows = np.argmax(truth.slot_agent[seen] == 14, axis=1)
    assert out.assoc[seen, rows, slot].min() > 0.99  # its report is associated with it at every step
    err = np.linalg.norm(out.mean[seen, slot] - scene.tracks.positions[14, seen], axis=1)
    steady = seen < first + 20  # seen without a gap while it steps out; then cars passing hide it
    assert err[steady].max() < 0.05
    # after a gap the stale belief is metres off; a component of the Gaussian sum (19% of the prior's
    # covariance at spread 0.9) trusts the report a little less than one Gaussian would
    assert err.max() < 0.2
    assert np.sqrt(np.linalg.eigvalsh(out.cov[seen, slot]).max(axis=1)).max() < 0.1
    # no other slot claims it
    others = np.delete(np.arange(16), slot)
    assert out.assoc[seen, rows][:, others].max() < 0.01


def test_two_pedestrians_appearing_together_take_two_slots(run):
    scene = two_pedestrians()
    _, truth, out = _filtered(run, scene)
    seen = np.flatnonzero(np.asarray(truth.slot_agent >= 0).any(1))
    assert seen[0] == 45 and (truth.slot_agent[45] >= 0).sum() == 2  # both at once
    slots = _region_slots(truth, 1)
    assert out.p_exists[44, slots].max() < 0.5
    assert out.p_exists[45:, slots].min() > 0.99
    for agent in (2, 3):
        rows = np.argmax(truth.slot_agent[45:] == agent, axis=1)
        taken = out.assoc[np.arange(45, 91), rows]  # [T', M]
        slot = int(np.argmax(taken[0]))
        assert slot in slots and taken[:, slot].min() > 0.99
        err = np.linalg.norm(out.mean[45:, slot] - scene.tracks.positions[agent, 45:], axis=1)
        assert err.max() < 0.1
    first = out.assoc[45, :2].argmax(1)
    assert first[0] != first[1]


def test_the_scan_is_the_online_loop(run):
    inputs, _ = scene_inputs(two_pedestrians(), MODEL)
    filt = SlotFilter(MODEL)
    steps = inputs.steps()
    step = jax.jit(filt.step)
    belief = jax.jit(filt.init)(jax.tree_util.tree_map(lambda x: x[0], steps))
    outs = []
    for t in range(50):  # past the step both pedestrians appear
        belief, out = step(belief, jax.tree_util.tree_map(lambda x, t=t: x[t], steps), t == 0)
        outs.append(out)
    whole = run(inputs)
    for name in ("p_exists", "mean", "cov", "elbo", "assoc"):
        np.testing.assert_allclose(
            np.stack([getattr(o, name) for o in outs]), getattr(whole, name)[:50], rtol=1e-9, atol=1e-12
        )


def test_a_rank_swap_of_the_boxes_and_a_pedestrian_appearing_elsewhere_leave_hidden_slots_be(run):
    # synthetic scene 2, step 1: a vehicle behind the ego takes object row 0 (the rows shift) and
    # a pedestrian appears at (76.6, -6.5), outside every slot's region; the shadows (the union of
    # the polygons, whatever their rows) still hide the slots, so their existence must not collapse
    # (it fell from 0.48 to 0 on every slot, the report charged to all of them)
    _, truth, out = _filtered(run, generate_scene(2, 0))
    assert truth.object_index[0, 0] != truth.object_index[1, 0]  # the ranks do swap
    assert np.all(out.p_exists[0, :4] > 0.4)
    assert np.all(out.p_exists[1, :4] > 0.4)
    assert np.all(np.linalg.norm(out.mean[1, :4] - out.mean[0, :4], axis=-1) < 2.0)  # no jump to the report


# --------------------------------------------------------------------------------------------------
# The filter as assumed-density filtering of the episode program


@dataclass(frozen=True)
class Still:
    """Pedestrians that do not move: ``s_t = s_{t-1}`` (a Delta transition, so that the episode's only
    latents are discrete and its evidence is exactly enumerable)."""

    state_dim: int = field(default=2, init=False)

    def initial(self, mean, cov):
        return mean, cov

    def predict(self, mean, cov):
        return mean, cov

    def transition(self, state):
        return dist.Delta(state, event_dim=1)


CAR = (10.0, -4.6, 0.0, 4.5, 1.9)


def tiny_episode(egos, flags, reports, obs_std=0.05):
    """One parked car, one slot (its whole shadow at step 0), one observation slot, the position a point
    mass on one of K = 4 Gauss-Hermite nodes (spread = 1), pedestrians that do not move; the ego at
    ``egos`` [T, 2], one step per second."""
    slots = PedestrianSlots(dynamics=Still(), association=PDA(num_obs_slots=1, obs_std=obs_std), slots_per_region=1,
                            points_per_axis=2, spread=1.0)
    model = SceneModel(slots, num_objects=1, ego=EgoMotion(dt=1.0))
    ego = jnp.asarray(egos, float)
    t_count = ego.shape[0]
    ego_init = ego[0] - jnp.array([1.0, 0.0])
    inputs = SceneInputs(ego_init, jnp.diff(jnp.concatenate([ego_init[None], ego]), axis=0), ego,
                         jnp.broadcast_to(jnp.asarray(CAR), (t_count, 1, 5)), jnp.ones((t_count, 1), bool),
                         jnp.asarray(flags, float)[:, None], jnp.asarray(reports, float)[:, None, :])
    return model, inputs


def exact_log_evidence(model, inputs):
    """log p(o_{0:T-1}) of the episode program: existence and the component enumerated, time unrolled
    under ``markov`` (numpyro.contrib.funsor's log_density under enum)."""
    program = enum(model.episode, first_available_dim=-2)
    return float(jax.jit(lambda i: log_density(program, (i,), {}, {})[0])(inputs))


def brute_force_log_evidence(model, inputs):
    """The same by a sum over (I, z) in numpy, from the model's parts: the regions' prior, the
    visibility of each node at each step, the PDA's per-pair term and the ego and object terms."""
    slots, vis = model.pedestrians, model.visibility
    steps = [inputs.step(t) for t in range(inputs.ego.shape[0])]
    prior = model.initial_prior(steps[0])
    comps = slots.components(prior, steps[0].boxes, steps[0].box_observed)
    nodes, log_w = np.asarray(comps.nodes[0]), np.asarray(comps.log_w[0])
    p = float(jax.nn.sigmoid(prior.logit_exists[0]))
    terms = []
    for exists, k in itertools.product((0, 1), range(len(nodes))):
        lp = np.log(p if exists else 1 - p) + log_w[k]
        for step in steps:
            visible = not bool(vis.hidden(model.visibility_field(step), jnp.asarray(nodes[k:k + 1]))[0])
            pair = slots.association.slot_log_likelihood(
                step.flag, step.obs, step.ego, jnp.array([bool(exists) and visible]), jnp.asarray(nodes[k:k + 1])
            )
            lp += float(jnp.sum(pair)) + float(model.constant_log_density(step))
        terms.append(lp)
    return float(np.logaddexp.reduce(terms))


def _nodes(model, inputs):
    prior = model.initial_prior(inputs.step(0))
    return np.asarray(model.pedestrians.components(prior).nodes[0])


def test_where_each_step_leaves_a_gaussian_the_filter_is_the_episodes_exact_evidence():
    # Why ADF is exact here: one slot (no association), point-mass components (every quantity a finite
    # sum), and no step but the last tells one position from another: at step 0 the car hides every
    # node, at step 1 (the ego beside the car) it hides none and nothing is reported. Both likelihoods are
    # constant over the nodes, so the posterior over them stays the prior, whose moment match is the
    # prior Gaussian again: the next step's nodes are the same nodes, and the ADF prior is the exact
    # predictive. The last step's report, at a node, needs no further step.
    egos = [[0, -1.75], [12, -1.75], [14, -1.75]]
    node = _nodes(*tiny_episode(egos[:1], [0], [[0, 0]]))[1]
    model, inputs = tiny_episode(egos, [0, 0, 1], [[0, 0], [0, 0], node + np.array([0.02, -0.03])])
    vis = model.visibility
    hidden = [np.asarray(vis.hidden(model.visibility_field(inputs.step(t)), jnp.asarray(_nodes(model, inputs))))
              for t in range(3)]
    assert hidden[0].all() and not hidden[1].any() and not hidden[2].any()  # the case is what it says
    exact = exact_log_evidence(model, inputs)
    np.testing.assert_allclose(exact, brute_force_log_evidence(model, inputs), rtol=1e-12)
    out = jax.jit(SlotFilter(model).run)(inputs)
    np.testing.assert_allclose(float(SlotFilter(model).log_evidence(inputs)), exact, rtol=1e-12)
    # step by step: each step's ELBO is log p(o_t | o_{<t}), the difference of the truncated episodes'
    truncated = [exact_log_evidence(*tiny_episode(egos[: t + 1], [0, 0, 1][: t + 1],
                                                  np.asarray(inputs.obs[: t + 1, 0]))) for t in range(3)]
    np.testing.assert_allclose(np.asarray(out.elbo), np.diff(truncated, prepend=0.0), rtol=1e-10)
    # and the beliefs say so: the revealed, empty shadow lowers P(I), the report at a node makes it ~1
    p = np.asarray(out.p_exists[:, 0])
    assert p[0] == pytest.approx(0.5) and p[1] < 0.02 and p[2] > 0.999


@pytest.mark.parametrize(
    ("egos", "flags", "reports", "obs_std", "gap"),
    [
        # the ego at (4, 1) sees three of the four nodes, empty: the exact belief keeps ~97 % of the slot on
        # the fourth, ADF moment-matches that to a Gaussian ~1.7 m wide and re-splits it onto new nodes, off
        # the fourth; then a report exactly where the exact belief has its mass: ADF scores it 4.81 nats low
        ([[0, -1.75], [4, 1.0], [14, -1.75]], [0, 0, 1], "node0", 0.5, 4.8073),
        # the same partial reveal, then the ego at (8, -1.75) sees one more node, empty: the exact belief has
        # almost no mass there, ADF's re-split nodes are all still hidden; its evidence is 0.002 nats high:
        # ADF is neither a lower nor an upper bound
        ([[0, -1.75], [4, 1.0], [8, -1.75]], [0, 0, 0], None, 0.05, -0.0019721),
    ],
)
def test_where_a_step_leaves_no_gaussian_the_filter_misses_the_evidence_by_a_pinned_gap(
    egos, flags, reports, obs_std, gap
):
    model, inputs = tiny_episode(egos, flags, [[0, 0]] * 3, obs_std)
    nodes = _nodes(model, inputs)
    hidden = np.asarray(model.visibility.hidden(model.visibility_field(inputs.step(1)), jnp.asarray(nodes)))
    np.testing.assert_array_equal(hidden, [True, False, False, False])  # the partial reveal of step 1
    if reports == "node0":
        inputs = inputs._replace(obs=inputs.obs.at[2, 0].set(jnp.asarray(nodes[0])))
    exact = exact_log_evidence(model, inputs)
    np.testing.assert_allclose(exact, brute_force_log_evidence(model, inputs), rtol=1e-12)
    adf = float(SlotFilter(model).log_evidence(inputs))
    assert exact - adf == pytest.approx(gap, abs=1e-4)
