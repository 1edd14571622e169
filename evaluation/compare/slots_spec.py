"""The inference comparison on one step of the scene model (issue 8): the ``slots`` entry of
:mod:`navsds.evaluation.compare`.

:func:`slots_spec` describes one step of :class:`~navsds.models.scene.SceneModel` given its prior
:class:`~navsds.models.association.SlotPrior` to the comparison runner: the discrete sites (existence,
component, association) enumerated everywhere, the comparison over the continuous positions (``spread <
1``), CAVI (:class:`~navsds.inference.guides.slots.SlotsGuide`) beside SVI and NUTS, scored on
``log p(o_t | s)`` and the existence Brier score. :func:`comparison_data` turns scenes into such a step
(``navsds compare --model slots``). The rows, the scores and what the comparison shows:
``docs/models/occlusion.rst``, "Inference algorithms compared on one step".
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
from numpyro import handlers

from navsds.datasets.types import Scene
from navsds.evaluation.compare.registry import ModelSpec, register_model
from navsds.evaluation.slot_labels import slot_labels
from navsds.inference.guides.slots import SlotsGuide, SlotsQState, posterior
from navsds.inference.slot_filter import SlotBelief, SlotFilter
from navsds.models.association import PDA, PedestrianSlots, SlotPrior
from navsds.models.scene import SceneInputs, SceneModel, StepInputs
from navsds.numerics.constants import is_possible

#: The comparison's default scene model: the 2 closest objects, one slot per occlusion region (M = L = 2).
DEFAULT_NUM_OBJECTS = 2
DEFAULT_SLOTS_PER_REGION = 1


def comparison_model(
    num_objects: int = DEFAULT_NUM_OBJECTS,
    slots_per_region: int = DEFAULT_SLOTS_PER_REGION,
    spread: float = 0.9,
    points_per_axis: int = 3,
    num_obs_slots: int | None = None,
) -> SceneModel:
    """A :class:`SceneModel` small enough to enumerate: M = ``num_objects * slots_per_region`` slots,
    L = ``num_obs_slots`` (default M) observation slots, K = ``points_per_axis^2`` components; the
    rest as the occlusion benchmark's default model."""
    slots = PedestrianSlots(
        association=PDA(num_obs_slots=num_obs_slots),
        slots_per_region=slots_per_region,
        spread=spread,
        points_per_axis=points_per_axis,
    )
    return SceneModel(slots, num_objects=num_objects)


def _site_names(model: SceneModel, inputs: StepInputs, prior: SlotPrior) -> tuple[list[str], list[str]]:
    """(continuous position sites ``.../state_m`` in slot order, discrete enumerated sites) of one step
    of ``model``, as its scopes name them (read from an abstract trace: no compile)."""
    names: dict[str, bool] = {}

    def record(key: jax.Array) -> int:
        trace = handlers.trace(handlers.seed(model, key)).get_trace(inputs, prior)
        for name, site in trace.items():
            if site["type"] == "sample" and not site["is_observed"]:
                names[name] = site["infer"].get("enumerate") == "parallel"
        return 0

    jax.eval_shape(record, jax.random.PRNGKey(0))
    states = [name for name, discrete in names.items() if not discrete]
    return states, [name for name, discrete in names.items() if discrete]


def _configurations(m: int) -> np.ndarray:
    """[2^M, M] every existence configuration (0/1), I_0 varying slowest."""
    return np.array(list(itertools.product((0, 1), repeat=m)), dtype=bool).reshape(2**m, m)


def existence_log_joint(model: SceneModel, positions: jax.Array, inputs: StepInputs, prior: SlotPrior) -> jax.Array:
    """[2^M] log p(I = config, o_t | s): every existence configuration (rows of ``_configurations``),
    association summed out, for slot positions ``positions`` [M, 2] (metres); includes the ego and
    object terms. The model's own observation term (:meth:`PDA.slot_log_likelihood`, the product of
    mixtures ``prod_l sum_m (1/M) g(o_l | I_m, s_m)``), so its logsumexp is log p(o_t | s)."""
    pda = model.pedestrians.association
    m = positions.shape[0]
    visible = ~model.visibility.hidden(model.visibility_field(inputs), positions)  # [M]
    configs = jnp.asarray(_configurations(m))
    pair = pda.slot_log_likelihood(inputs.flag, inputs.obs, inputs.ego, configs & visible[None], positions)  # [C, L, M]
    obs = jnp.sum(jax.nn.logsumexp(pair, axis=-1) - jnp.log(m), axis=-1)  # [C]
    log_p = jnp.stack([-jax.nn.softplus(prior.logit_exists), -jax.nn.softplus(-prior.logit_exists)], -1)  # [M, 2]
    log_prior = jnp.sum(jnp.where(configs, log_p[:, 1], log_p[:, 0]), axis=-1)
    return log_prior + obs + model.constant_log_density(inputs)


def existence_probabilities(
    model: SceneModel, draws: Mapping[str, jax.Array], inputs: StepInputs, prior: SlotPrior
) -> jax.Array:
    """[M] P(I_m = 1 | o_t) ~ mean_s P(I_m = 1 | s_s, o_t) from position draws ``draws``
    (``.../state_m`` -> [S, 2]): each draw's exact conditional, averaged (Rao-Blackwellised)."""
    states, _ = _site_names(model, inputs, prior)
    pos = jnp.stack([jnp.asarray(draws[name]) for name in states], axis=1)  # [S, M, 2]
    configs = jnp.asarray(_configurations(len(states)), pos.dtype)

    def one(p: jax.Array) -> jax.Array:
        w = jax.nn.softmax(existence_log_joint(model, p, inputs, prior))
        return w @ configs

    return jnp.mean(jax.vmap(one)(pos), axis=0)


def position_log_prior(model: SceneModel, positions: jax.Array, inputs: StepInputs, prior: SlotPrior) -> jax.Array:
    """log p(s) [scalar]: the slots' Gaussian-sum priors at ``positions`` [M, 2], components summed."""
    comps = model.pedestrians.components(prior, inputs.boxes, inputs.box_observed)
    comp = dist.MultivariateNormal(comps.nodes[..., :2], covariance_matrix=comps.comp_cov[:, None, :2, :2])
    return jnp.sum(jax.nn.logsumexp(comps.log_w + comp.log_prob(positions[:, None, :]), axis=-1))


def brier_score(p_exists: jax.Array, occupied: np.ndarray, valid: np.ndarray) -> float:
    """mean over valid slots of (P(I_m = 1) - y_m)^2 (``p_exists``, ``occupied``, ``valid``: [M])."""
    p = np.asarray(p_exists)[valid]
    return float(np.mean((p - occupied[valid].astype(float)) ** 2))


def _check_train(train: Any) -> tuple[StepInputs, SlotPrior]:
    if not (isinstance(train, tuple | list) and len(train) == 2):
        raise ValueError(f"slots: train must be (StepInputs, SlotPrior), got {type(train).__name__}")
    inputs, prior = train
    if not isinstance(inputs, StepInputs) or not isinstance(prior, SlotPrior):
        raise ValueError(
            f"slots: train must be (StepInputs, SlotPrior), got ({type(inputs).__name__}, {type(prior).__name__})"
        )
    inputs = StepInputs(*(jnp.asarray(a) for a in inputs))
    prior = SlotPrior(*(jnp.asarray(a) for a in prior))
    return inputs, prior


def slots_spec(
    train: tuple[StepInputs, SlotPrior],
    test: None = None,
    *,
    model: SceneModel | None = None,
    occupied: Sequence[bool] | np.ndarray | None = None,
    scene: str = "",
    step: int = -1,
) -> ModelSpec:
    """One step of ``model`` (default :func:`comparison_model`) as the comparison sees it.

    Args:
        train: ``(inputs, prior)``, the model's arguments: the step's :class:`StepInputs` (N object
            rows, L observation slots) and its :class:`SlotPrior` (M slots).
        test: must be None: one step has no held-out data (``heldout_ll`` is n/a).
        model: the scene model; ``spread`` must be below 1 (module docstring).
        occupied: [M] bool, the truth for the Brier score (slot m holds a pedestrian); None: no task metric.
        scene, step: where the step comes from (:func:`comparison_data`), for the run's record only.

    Raises:
        ValueError: a malformed ``train``, a ``test``, ``spread = 1``, or ``occupied`` of the wrong size.
    """
    del scene, step  # provenance: recorded in the run's config by run_comparison, not used here
    inputs, prior = _check_train(train)
    if test is not None:
        raise ValueError("slots: test must be None (one step has no held-out data; pass the truth as occupied=)")
    model = comparison_model() if model is None else model
    if not isinstance(model, SceneModel):
        raise ValueError(f"slots: model must be a SceneModel, got {type(model).__name__}")
    if not model.pedestrians.spread < 1.0:
        raise ValueError(
            "slots: model.pedestrians.spread must be < 1 (spread = 1 leaves no continuous latent site to compare on)"
        )
    guide = SlotsGuide(model)
    guide.check_input(inputs, prior)
    m, l_slots, k = model.num_slots, model.num_obs_slots, model.pedestrians.num_components
    states, discrete = _site_names(model, inputs, prior)
    valid = np.asarray(is_possible(prior.logit_exists))  # padding slots (no region) never exist: not scored
    if occupied is not None:
        occupied = np.asarray(occupied, bool)
        if occupied.shape != (m,):
            raise ValueError(f"slots: occupied must be [M] = [{m}] bool, got shape {occupied.shape}")
        if not valid.any():
            raise ValueError("slots: occupied given, but the prior has no valid slot (all logit_exists IMPOSSIBLE)")

    def positions(values: Mapping[str, jax.Array]) -> jax.Array:
        return jnp.stack([values[name] for name in states])  # [M, 2]

    def pointwise(values: Mapping[str, jax.Array], args: tuple) -> jax.Array:
        step_inputs, step_prior = args
        return jax.nn.logsumexp(existence_log_joint(model, positions(values), step_inputs, step_prior))[None]

    def init_values(key: jax.Array) -> dict[str, jax.Array]:
        # CAVI's gated start (module docstring): each slot's Q(s | I = 1) mean
        state = guide.init(key, inputs, prior)
        mean = posterior(guide.terms(inputs, prior), state).mean[:, :2]
        return {name: mean[j] for j, name in enumerate(states)}

    metric = guide_metric = None
    if occupied is not None:
        p_from_draws = jax.jit(lambda d, i, p: existence_probabilities(model, d, i, p))

        def metric(draws: dict[str, jax.Array], args: tuple | None) -> float:
            return brier_score(p_from_draws(draws, inputs, prior), occupied, valid)

        def guide_metric(state: SlotsQState, train_args: tuple, test_args: tuple | None) -> float:
            return brier_score(jax.nn.sigmoid(state.logit_exists), occupied, valid)

    return ModelSpec(
        name="slots",
        model=model,
        train_args=(inputs, prior),
        test_args=None,
        pointwise_log_likelihood=pointwise,
        discrete_sites=tuple(discrete),
        algorithms=("cavi", "svi_delta", "svi_normal", "svi_lowrank", "nuts"),
        cavi_guide=lambda point_estimate: _cavi_guide(guide, point_estimate),
        init_values=init_values,
        task_metric=metric,
        task_metric_name="brier_exists",
        # the largest enumerated factor (2^M existence configurations x M associations x L slots)
        # and the components
        size=2**m * m * l_slots + m * k,
        # TraceEnum_ELBO takes this model with L = 1 too (numpyro #1448 does not bite: checked against
        # the collapsed model, equal to rounding), so SVI's AutoDelta / AutoNormal enumerate
        enum_elbo=True,
        guide_task_metric=guide_metric,
        task_metric_without_test=True,
        train_size=1,  # one step: one item of pointwise_log_likelihood
    )


def _cavi_guide(guide: SlotsGuide, point_estimate: bool) -> SlotsGuide:
    if point_estimate:
        raise ValueError("slots: SlotsGuide has no point-estimate (MAP-EM) mode")
    return guide


register_model("slots", slots_spec)


# --------------------------------------------------------------------------------------------------
# From scenes


@functools.lru_cache(maxsize=4)
def _filtered(model: SceneModel):
    """The jitted CAVI filter of ``model`` over a scene, ``SceneInputs -> SlotPrior`` [T, ...]: the
    posterior after each step, logits kept (the filter's own output holds P(I), which rounds to 0 or 1
    where the logit does not). One compile per model, as the occlusion benchmark's runner."""
    filt = SlotFilter(model)

    def run(inputs: SceneInputs) -> SlotPrior:
        steps = inputs.steps()
        belief = filt.init(jax.tree_util.tree_map(lambda x: x[0], steps))

        def body(b: SlotBelief, xs: tuple) -> tuple[SlotBelief, SlotPrior]:
            t, step_inputs = xs
            b, _ = filt.step(b, step_inputs, t == 0)
            return b, b.prior

        return jax.lax.scan(body, belief, (jnp.arange(inputs.ego.shape[0]), steps))[1]

    return jax.jit(run)


def step_prior(model: SceneModel, inputs: SceneInputs, step: int, posteriors: SlotPrior | None = None) -> SlotPrior:
    """The prior of step ``step`` of ``inputs``: the polygon prior at 0, else the CAVI filter
    (:class:`~navsds.inference.slot_filter.SlotFilter`) run over steps 0..step-1 and its last
    posterior predicted by the slots' dynamics. ``posteriors``: the filter's run, if already done."""
    if not 0 <= step < inputs.ego.shape[0]:
        raise ValueError(f"step must be in [0, {inputs.ego.shape[0]}), got {step}")
    if step == 0:
        return model.initial_prior(inputs.step(0))
    posteriors = _filtered(model)(inputs) if posteriors is None else posteriors
    last = jax.tree_util.tree_map(lambda x: x[step - 1], posteriors)
    return SlotFilter(model).predict(SlotBelief(last, None, None))


def comparison_data(
    scenes: Sequence[Scene],
    *,
    seed: int = 0,
    agent_type: str = "pedestrian",
    model: SceneModel | None = None,
    steps_before_reveal: int = 0,
    doubt: float = 0.02,
) -> tuple[tuple[StepInputs, SlotPrior], None, dict[str, Any]]:
    """``(train, test, options)`` of ``navsds compare --model slots``: one step with hidden-pedestrian
    evidence, from the first scene (in order) that has one.

    The step: a target pedestrian (unseen at step 0) that a slot covers (:func:`.slot_labels`) is
    reported by the sensor for the first time at step r (its reveal: the region is partly in view
    and the report comes in); the step is ``r - steps_before_reveal`` (>= 1; e.g. 1: the step before,
    negative evidence only), its prior the CAVI filter's prediction from the steps before
    (:func:`step_prior`). A step counts only if the filter is still in doubt about that slot there,
    ``doubt < P(I_m = 1) < 1 - doubt`` under the step's prior (a slot another pedestrian's reports
    have taken, ``P = 1``, says nothing about the hidden one).

    ``seed`` and ``agent_type`` are not used: the scenes fix the step, and the slots are about
    pedestrians whatever the agent type. ``model`` defaults to :func:`comparison_model`.

    Returns:
        train ``(StepInputs, SlotPrior)``, test None (one step has no held-out data), and the builder
        options ``{"model", "occupied", "scene", "step"}`` (:func:`slots_spec`).

    Raises:
        ValueError: bad ``steps_before_reveal`` / ``doubt``, or no scene has such a step (the message
            says what was looked for).
    """
    del seed, agent_type
    if steps_before_reveal < 0:
        raise ValueError(f"steps_before_reveal must be >= 0, got {steps_before_reveal}")
    if not 0.0 <= doubt < 0.5:
        raise ValueError(f"doubt must be in [0, 0.5), got {doubt}")
    model = comparison_model() if model is None else model
    for scene in scenes:
        if scene.tracks.ego_index is None:
            continue
        labels = slot_labels(scene, model)
        inputs, truth, occupied, slot_of = labels.inputs, labels.truth, labels.occupied, labels.slot_of
        reveal = truth.reveal_steps()  # scene agent -> first report step
        ped = np.asarray(truth.pedestrian_index)
        candidates = sorted(
            (reveal[int(ped[i])] - steps_before_reveal, int(slot_of[i]))
            for i in np.flatnonzero(slot_of >= 0)
            if int(ped[i]) in reveal and reveal[int(ped[i])] - steps_before_reveal >= 1
        )
        if not candidates:
            continue
        posteriors = _filtered(model)(inputs)
        for step, slot in candidates:
            # the prior's P(I) is the last posterior's: prediction moves the states only
            if doubt < float(jax.nn.sigmoid(posteriors.logit_exists[step - 1, slot])) < 1.0 - doubt:
                prior = step_prior(model, inputs, step, posteriors)
                options = {"model": model, "occupied": occupied, "scene": scene.id, "step": step}
                return (inputs.step(step), prior), None, options
    raise ValueError(
        f"scenes: none of the {len(scenes)} scenes has a target pedestrian (unseen at step 0) inside a slot's "
        f"gate (num_objects={model.num_objects}, slots_per_region={model.pedestrians.slots_per_region}) that the "
        f"sensor reports later, with the filter in doubt about the slot ({doubt} < P(I) < {1 - doubt}) "
        f"{steps_before_reveal} step(s) before the report; pass more scenes"
    )


__all__ = [
    "comparison_data",
    "comparison_model",
    "existence_log_joint",
    "existence_probabilities",
    "position_log_prior",
    "slots_spec",
    "step_prior",
]
