"""The inference comparison on one step of the scene model (navsds.evaluation.compare.slots_spec): the
spec's likelihood terms are the numpyro model's, CAVI's closed-form ELBO is numpyro's Monte Carlo
where its approximations are exact, CAVI and SVI reach the exact posterior of a step small enough
to integrate on a grid, and ``navsds compare --model slots`` writes its table.

The steps are tiny (one or two slots, two observation slots): the cost is compilation."""

import csv
import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from numpyro import handlers

from navsds.cli import main
from navsds.evaluation import compare
from navsds.evaluation.compare import enumerated_log_joint, monte_carlo_neg_elbo, run_comparison
from navsds.evaluation.compare.slots_spec import (
    comparison_data,
    comparison_model,
    existence_log_joint,
    existence_probabilities,
    position_log_prior,
    slots_spec,
)
from navsds.inference.guides.slots import SlotsGuide
from navsds.models.association import IMPOSSIBLE
from navsds.models.visibility import points_hidden
from tests.models.test_association import tiny_case


@pytest.mark.slow
def test_the_spec_likelihood_is_the_numpyro_model_with_the_discrete_sites_summed():
    # two slots (one in the shadow, one in the open), a report near slot 0's visible part and an
    # unflagged slot: every term of the product of mixtures is in play
    model, inputs, prior = tiny_case(2, [1, 0], [[6.3, -3.4], [0.0, 0.0]], spread=0.7, points_per_axis=3)
    spec = slots_spec((inputs, prior), model=model)
    args = spec.train_args
    # positions: at the report, in the shadow, in the open, and one of each slot's far tail
    pos = jnp.array([[[6.3, -3.4], [0.0, 3.0]], [[12.0, -7.0], [6.35, -3.45]], [[1.0, 1.0], [20.0, -9.0]]])
    assert np.asarray(points_hidden(model.visibility_field(inputs), pos.reshape(-1, 2))).any()  # hidden ones too
    values = {"scene/slots/state_0": pos[:, 0], "scene/slots/state_1": pos[:, 1]}
    configs = jnp.array([[0, 0], [0, 1], [1, 0], [1, 1]], dtype=float)  # the rows of existence_log_joint

    def conditioned(v, config):  # numpyro's log p(o, s, I = config), components and association summed
        fixed = handlers.condition(model, data={"scene/slots/exists_0": config[0], "scene/slots/exists_1": config[1]})
        return enumerated_log_joint(fixed)(v, args)

    want = jax.jit(jax.vmap(jax.vmap(conditioned, in_axes=(None, 0)), in_axes=(0, None)))(values, configs)

    @jax.jit  # one compile, not op-by-op dispatch
    def ours(v):
        p = jnp.stack([v["scene/slots/state_0"], v["scene/slots/state_1"]], 1)
        log_s = jax.vmap(lambda q: position_log_prior(model, q, inputs, prior))(p)
        ll = jax.vmap(spec.pointwise_log_likelihood, in_axes=(0, None))(v, args)[:, 0]
        joint = jax.vmap(lambda q: existence_log_joint(model, q, inputs, prior))(p)
        first = {k: x[:1] for k, x in v.items()}
        return ll + log_s, joint + log_s[:, None], existence_probabilities(model, first, *args)

    total, joint, p_first = ours(values)
    np.testing.assert_allclose(joint, want, rtol=1e-10)
    np.testing.assert_allclose(total, jax.nn.logsumexp(want, axis=1), rtol=1e-10)
    # the conditional P(I | s, o) moves: the report makes slot 0 at the report exist, the open slot 1
    # (visible, and an observation slot unflagged) less likely than its prior
    assert p_first[0] > 0.99 and p_first[1] < 0.5 * float(prior.p_exists[1])


@pytest.mark.slow
def test_cavi_monte_carlo_elbo_equals_the_closed_form_where_a1_a2_are_exact():
    # spread = 1: positions on the nodes, A2 exact; Q(z) only on visible nodes and each report at a
    # visible place: A1 exact (a flagged slot explained by a visible node is the model's Gaussian term
    # however far the node). So the guide's closed-form ELBO is the numpyro model's, on any such
    # state; away from the optimum (random Q(I), Q(z), Q(c)) the estimate has variance to test against
    model, inputs, prior = tiny_case(2, [1, 1, 0], [[0.0, 0.0]] * 3, spread=1.0, obs_std=0.5)
    guide = SlotsGuide(model)
    terms = jax.jit(guide.terms)(inputs, prior)
    nodes, visible = np.asarray(terms.nodes), np.asarray(terms.node_visible) > 0
    reports = np.stack([nodes[j, np.flatnonzero(visible[j])[0]] for j in range(2)] + [np.zeros(2)]) + 0.1
    reports[2] = 0.0
    assert not np.asarray(points_hidden(model.visibility_field(inputs), jnp.asarray(reports[:2]))).any()
    assert (~visible).any()  # slot 0 has hidden nodes, which Q(z) leaves out
    inputs = inputs._replace(obs=jnp.asarray(reports))
    state = jax.jit(guide.init)(jax.random.PRNGKey(0), inputs, prior)
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    allowed = visible & (np.asarray(terms.log_w) > 0.5 * IMPOSSIBLE)
    noisy = jnp.where(allowed, jax.random.normal(keys[1], allowed.shape), IMPOSSIBLE)
    state = state._replace(
        logit_exists=jax.random.normal(keys[0], (2,)),
        log_q_comp=jax.nn.log_softmax(noisy, axis=1),
        log_q_assoc=jax.nn.log_softmax(jax.random.normal(keys[2], (3, 2)), axis=1),
    )
    # the CAVI row's estimate: numpyro's Trace_ELBO of guide.bind(state) against the model
    mc, se = monte_carlo_neg_elbo(model, guide.bind(state), (inputs, prior), jax.random.PRNGKey(2), 4000)
    closed = -float(jax.jit(guide.elbo)(state, inputs, prior))
    assert se > 0.05  # the check has teeth
    assert abs(mc - closed) < 4 * se, (mc, closed, se)


def _exact_one_slot(model, inputs, prior):
    """log p(o) and P(I = 1 | o) of one slot and unflagged observation slots, the position integrated
    on a 2 cm grid: p(o | I = 1, s) = prod_l (1 - p_d v(s) - p_fa (1 - v(s))) N(y_l; padding, sigma^2)
    (the association module's formula), p(o | I = 0) the same with v = 0."""
    pda = model.pedestrians.association
    comps = jax.jit(model.pedestrians.components)(prior, inputs.boxes, inputs.box_observed)
    nodes, w, r = np.asarray(comps.nodes[0, :, :2]), np.exp(np.asarray(comps.log_w[0])), np.asarray(comps.comp_cov[0])
    sd = np.sqrt(np.diag(r))
    h = 0.02
    gx, gy = np.meshgrid(
        np.arange(nodes[:, 0].min() - 7 * sd[0], nodes[:, 0].max() + 7 * sd[0], h),
        np.arange(nodes[:, 1].min() - 7 * sd[1], nodes[:, 1].max() + 7 * sd[1], h),
        indexing="ij",
    )
    pts = np.stack([gx.ravel(), gy.ravel()], -1)
    visible = ~np.asarray(jax.jit(points_hidden)(model.visibility_field(inputs), jnp.asarray(pts)))
    r_inv = np.linalg.inv(r)
    seen = []  # per component: P(v(s) = 1 | z)
    for node in nodes:
        d = pts - node
        dens = np.exp(-0.5 * np.einsum("pi,ij,pj->p", d, r_inv, d)) / (2 * np.pi * np.sqrt(np.linalg.det(r)))
        assert abs(dens.sum() * h * h - 1) < 1e-6  # the grid holds each component
        seen.append(np.sum(dens * visible) / np.sum(dens))
    seen = np.array(seen)
    n_obs = inputs.flag.shape[0]
    assert not np.asarray(inputs.flag).any()
    pad = np.sum(-0.5 * (np.asarray(inputs.obs) / pda.obs_std) ** 2 - np.log(np.sqrt(2 * np.pi) * pda.obs_std))
    pi = float(prior.p_exists[0])
    p1 = pi * np.sum(w * (seen * (1 - pda.p_detect) ** n_obs + (1 - seen) * (1 - pda.p_false) ** n_obs))
    p0 = (1 - pi) * (1 - pda.p_false) ** n_obs
    log_p = np.log(p1 + p0) + pad + float(model.constant_log_density(inputs))
    return log_p, p1 / (p1 + p0)


@pytest.mark.slow
def test_cavi_and_svi_reach_the_exact_posterior_of_a_one_slot_step():
    # one slot partly in the car's shadow, two unflagged observation slots: negative evidence only
    # ("it should have been seen where the region is in view"); the position prior is a 9-component
    # Gaussian sum (spread 0.7), so the step is small enough to integrate on a grid
    model, inputs, prior = tiny_case(1, [0, 0], [[0.0, 0.0]] * 2, spread=0.7, points_per_axis=3, p_false=0.05)
    log_p, p_exact = _exact_one_slot(model, inputs, prior)
    assert float(prior.p_exists[0]) - p_exact > 0.05  # the evidence moves P(I = 1) from the prior 0.4
    result = run_comparison(
        "slots",
        (inputs, prior),
        None,
        ["cavi", "svi_normal"],
        svi_steps=3000,
        num_checkpoints=3,
        # Adam at 1e-2, then decayed 100-fold over the last third: the last iterate is the optimum,
        # not one of Adam's jittering ones (P(I) would move by +-0.02 with them)
        optimizer=optax.adam(optax.exponential_decay(1e-2, 1000, 0.01, transition_begin=2000)),
        num_draws=1000,
        num_elbo_particles=1000,
        model_options={"model": model, "occupied": [False]},
    )
    cavi, svi = result["cavi"], result["svi_normal"]
    assert svi.objective == "TraceEnum_ELBO"  # existence and components summed out exactly
    # occupied = [False]: the Brier score of the one slot is P(I = 1)^2
    p_cavi = math.sqrt(cavi.scores["task_metric"])
    conditional = jax.jit(lambda d: existence_probabilities(model, d, inputs, prior)[0])
    p_svi = float(conditional(svi.draws))
    assert svi.scores["task_metric"] == pytest.approx(p_svi**2, rel=1e-9)
    # CAVI: Q(I) is exact given its visibility quadrature A2 (v at the 9 nodes in place of its mean
    # over each component): +0.015 here
    assert abs(p_cavi - p_exact) < 0.03, (p_cavi, p_exact)
    # SVI: q(s) times the exact conditional P(I | s, o), -0.035 here. The visibility is an indicator,
    # so the likelihood is piecewise constant in s and its reparameterised gradient is zero: q(s)
    # stays the fit to the prior and P(I) the prior's average of the conditional
    assert abs(p_svi - p_exact) < 0.06, (p_svi, p_exact)
    comps = model.pedestrians.components(prior, inputs.boxes, inputs.box_observed)
    k1, k2 = jax.random.split(jax.random.PRNGKey(5))
    z = jax.random.categorical(k1, comps.log_w[0], shape=(20000,))
    chol = jnp.linalg.cholesky(comps.comp_cov[0, :2, :2])
    from_prior = comps.nodes[0, z, :2] + jax.random.normal(k2, (20000, 2)) @ chol.T
    assert abs(p_svi - float(conditional({"scene/slots/state_0": from_prior}))) < 0.025
    for row in (cavi, svi):
        # the importance-sampled evidence is the exact one (1000 draws, k-hat < 0.7) ...
        assert row.scores["psis_khat"] < 0.7, row.algorithm
        assert row.scores["log_evidence_is"] == pytest.approx(log_p, abs=0.1), row.algorithm
        # ... and numpyro's Monte-Carlo ELBO of the exact model is a bound below it
        assert -row.scores["neg_elbo_mc"] < log_p + 3 * row.scores["neg_elbo_mc_se"], row.algorithm
    # the closed form is the ELBO of the model with A2: not a bound of the exact model, but close
    assert abs(-cavi.scores["loss_own"] - log_p) < 0.1
    assert result.config["train_size"] == 1 and any("no heldout_ll" in note for note in cavi.notes)


def test_psis_on_a_piecewise_constant_log_likelihood_is_a_note_not_a_crash():
    # one unflagged step's log-likelihood takes two values (the position visible or hidden): arviz
    # fits no Pareto tail to tied values and raises; the runner reports that in the row instead
    import arviz as az

    ll = np.where(np.arange(400) % 3 == 0, -1.0, -3.0).reshape(2, 200, 1)
    draws = np.random.default_rng(0).normal(size=(2, 200))
    dt = az.from_dict({"posterior": {"x": draws}, "log_likelihood": {"obs": ll}})
    res = compare.AlgorithmResult("nuts", "nuts", 0)
    assert compare.scoring.psis_or_note(res, "elpd_loo", lambda: az.loo(dt, var_name="obs")) is None
    assert res.notes and "no elpd_loo" in res.notes[0] and "arviz" in res.notes[0]


def test_bad_input_raises_value_error_naming_it():
    model, inputs, prior = tiny_case(2, [1, 0], [[6.3, -3.4], [0.0, 0.0]], spread=0.7)
    with pytest.raises(ValueError, match="train must be"):
        slots_spec(inputs, model=model)
    with pytest.raises(ValueError, match="train must be"):
        slots_spec((prior, inputs), model=model)
    with pytest.raises(ValueError, match="test must be None"):
        slots_spec((inputs, prior), (inputs, prior), model=model)
    with pytest.raises(ValueError, match="spread must be < 1"):
        slots_spec((inputs, prior), model=tiny_case(2, [1, 0], [[0.0, 0.0]] * 2, spread=1.0)[0])
    with pytest.raises(ValueError, match="occupied must be"):
        slots_spec((inputs, prior), model=model, occupied=[True])
    with pytest.raises(ValueError, match="observation slots"):  # the guide's check: L does not match
        slots_spec((inputs._replace(flag=inputs.flag[:1], obs=inputs.obs[:1]), prior), model=model)
    with pytest.raises(ValueError, match="steps_before_reveal"):
        comparison_data([], steps_before_reveal=-1)
    with pytest.raises(ValueError, match="scenes: none of the 0 scenes"):
        comparison_data([])
    with pytest.raises(ValueError, match="point-estimate"):
        slots_spec((inputs, prior), model=model).cavi_guide(True)


@pytest.mark.slow
def test_cli_compare_slots_writes_a_row_per_algorithm(tmp_path, monkeypatch, capsys):
    # the CLI's own wiring (scenes -> comparison_data -> run_comparison -> files); the algorithms and
    # their settings are cut to what this test can afford (`navsds compare` runs all five). Scene 0 of
    # seed 5 has the step: a hidden pedestrian's first report comes in while the filter gives its
    # slot P(I) = 0.36 (with seed 0 the first such scene is the fifth)
    seen = {}

    def small(model, train, test, **kwargs):
        seen.update(train=train, options=kwargs["model_options"])
        run = partial(run_comparison, svi_steps=200, num_checkpoints=2, num_draws=200, num_elbo_particles=200)
        return run(model, train, test, ["cavi", "svi_delta"], **kwargs)

    monkeypatch.setattr(compare, "run_comparison", small)
    assert main(["compare", "--model", "slots", "--scenes", "1", "--seed", "5", "--out", str(tmp_path)]) == 0
    inputs, prior = seen["train"]
    options = seen["options"]
    assert options["scene"] == "synthetic-5-0000" and options["occupied"].tolist() == [True, False]
    assert np.asarray(inputs.flag).sum() >= 1 and 0.02 < float(prior.p_exists[0]) < 0.98
    assert options["model"] == comparison_model()
    with (tmp_path / "compare_slots.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["algorithm"] for r in rows] == ["cavi", "svi_delta"]
    for row in rows:
        assert row["status"] == "ok", row["notes"]
        for col in ("compile_s", "run_s", "loss_own", "neg_elbo_mc", "brier_exists"):
            assert math.isfinite(float(row[col])), (row["algorithm"], col)
        assert 0.0 <= float(row["brier_exists"]) <= 1.0
    assert math.isfinite(float(rows[0]["log_evidence_is"]))  # CAVI's draws; AutoDelta is a point
    md = (tmp_path / "compare_slots.md").read_text()
    assert "| cavi |" in md and "| svi_delta |" in md and "brier_exists" in md and "train 1," in md
    assert md in capsys.readouterr().out
    assert (tmp_path / "compare_slots_elbo.png").stat().st_size > 10_000
