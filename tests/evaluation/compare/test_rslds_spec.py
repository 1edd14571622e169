"""The recurrent ARHMM in the inference comparison (navsds.evaluation.compare.rslds_spec): its z-summed
log density against numpyro's enumeration of the SLDS, MAP fits reaching the true parameters'
objective on data sampled from the model, a real ADE, and ``navsds compare --model rslds``.

Data are a few short sequences sampled from a known 2-state, 2-D recurrent ARHMM by the SLDS model
itself; the cost of the module is compilation (every algorithm's fit and scores)."""

import csv
import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from numpyro.infer import Predictive
from numpyro.infer.util import log_density

from navsds.cli import main
from navsds.evaluation import compare
from navsds.evaluation.compare import AlgorithmSpec, enumerated_log_joint, run_comparison
from navsds.evaluation.compare.rslds_spec import comparison_data, forecast_ade, rslds_spec
from navsds.inference.collapsed import MarginalARHMM, observed_log_likelihood
from navsds.inference.guides.laplace_em import SLDSGuide
from navsds.models.slds import SLDS
from navsds.models.slds_params import SLDSParams
from navsds.models.slds_transitions import RecurrentTransitions, StationaryTransitions

pytestmark = pytest.mark.slow

K, D, B, T = 2, 2, 6, 25


def rotation(angle):
    return np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])


# state 0 circles slowly, state 1 drifts up; the recurrence switches to state 1 for x_0 > 0 and
# back for x_0 < 0 (with sticky z_{t-1} logits), so both the dynamics and the switching are learnable
TRUE = SLDSParams(
    log_init=jnp.log(jnp.array([0.5, 0.5])),
    trans_logits=jnp.array([[1.5, -1.5], [-1.5, 1.5]]),
    R=jnp.array([[-3.0, 0.0], [3.0, 0.0]]),
    r=jnp.zeros(2),
    init_mean=jnp.array([[1.0, 0.0], [-1.0, 0.5]]),
    init_cov=jnp.stack([0.3 * jnp.eye(2)] * 2),
    A=jnp.asarray(np.stack([0.97 * rotation(0.25), 0.9 * np.eye(2)])),
    b=jnp.array([[0.0, 0.0], [0.05, 0.2]]),
    Q=jnp.stack([0.01 * jnp.eye(2), 0.02 * jnp.eye(2)]),
    C=jnp.eye(2),
    d=jnp.zeros(2),
    obs_var=jnp.ones(2),
)


def slds():
    return SLDS(K, D, transitions=RecurrentTransitions(), emissions=None, name="rslds")


def sample_sequences(seed, num_sequences, num_steps):
    """[B, T, D] paths drawn from the SLDS model at the true parameters (jitted: eager numpyro
    dispatches the scan op by op, tens of seconds)."""
    model = slds()
    predictive = Predictive(model, params=model.site_values(TRUE), num_samples=1, return_sites=["rslds/x"])
    draw = jax.jit(lambda key: predictive(key, num_sequences=num_sequences, num_steps=num_steps)["rslds/x"][0])
    return jnp.swapaxes(draw(jax.random.PRNGKey(seed)), 0, 1)


@pytest.fixture(scope="module")
def data():
    x = sample_sequences(0, B + 3, T)  # one compilation: train and held-out sequences in one draw
    return x[:B], x[B:]


def test_pointwise_log_likelihood_is_the_slds_with_z_enumerated(data):
    train, _ = data
    # ragged: the last two sequences padded (garbage after their end), so the masks are exercised
    lengths = np.array([T, T, T, T, 15, 9])
    mask = jnp.asarray(np.arange(T) < lengths[:, None])
    obs = jnp.where(mask[..., None], train, 1e3)
    spec = rslds_spec((obs, mask), num_states=K)
    sites = slds().site_values(TRUE)
    pointwise = jax.jit(spec.pointwise_log_likelihood)(sites, spec.train_args)  # [B]
    assert pointwise.shape == (B,)
    # the per-sequence forward algorithm of the SLDSGuide (an independent implementation); jitted,
    # as below: eager numpyro and eager scans compile op by op, seconds each
    exact = jax.jit(observed_log_likelihood, static_argnums=0)(slds(), TRUE, spec.train_args[0], mask)
    np.testing.assert_allclose(pointwise, exact, rtol=1e-12)
    # numpyro's funsor enumeration of the SLDS model itself: log p(x, θ) with z summed out, against
    # the comparison model's log joint (its factor) and the pointwise sum plus the log prior
    enumerated = float(enumerated_log_joint(slds())(sites, (spec.train_args[0], mask)))
    own = float(jax.jit(lambda v: log_density(spec.model, spec.train_args, {}, v)[0])(sites))
    assert own == pytest.approx(enumerated, rel=1e-11)
    log_prior = float(jax.jit(slds().log_prior)(TRUE))
    assert float(jnp.sum(pointwise) + log_prior) == pytest.approx(enumerated, rel=1e-11)
    # and a padded sequence scores as its unpadded self
    short = jax.jit(spec.pointwise_log_likelihood)(sites, (train[4:5, :15], jnp.ones((1, 15), bool)))
    np.testing.assert_allclose(short[0], pointwise[4], rtol=1e-12)


def true_log_joint(spec):
    return float(jax.jit(lambda v: log_density(spec.model, spec.train_args, {}, v)[0])(slds().site_values(TRUE)))


@pytest.fixture(scope="module")
def map_fits(data):
    train, test = data
    result = run_comparison(
        "rslds",
        train,
        test,
        # AutoDelta with Adam from 3e-2 decaying to 3e-4: a constant step ends oscillating around the
        # MAP (the precisions make the log joint steep), a few nats below it
        [
            "map_em",
            AlgorithmSpec("svi_delta", "svi", "delta", optimizer=optax.adam(optax.exponential_decay(3e-2, 3000, 1e-2))),
        ],
        seed=1,
        cavi_steps=60,
        svi_steps=3000,
        num_checkpoints=3,
        model_options={"num_states": K, "context": 5, "forecast_samples": 256},
    )
    return rslds_spec(train, test, num_states=K, context=5), result


def test_map_fits_reach_the_true_parameters_objective(map_fits):
    spec, result = map_fits
    truth = true_log_joint(spec)
    sites = slds().site_values(TRUE)
    true_ll = float(jnp.sum(jax.jit(spec.pointwise_log_likelihood)(sites, spec.train_args)))
    for name in ("map_em", "svi_delta"):
        fit = result[name]
        assert fit.status == "ok", fit.notes
        # a MAP estimate maximises log p(x, θ): at least the truth's, up to 1 nat of optimiser slack
        # (SVI's last Adam iterates, MAP-EM's L-BFGS M-step on the recurrence)
        assert -fit.scores["neg_elbo_mc"] >= truth - 1.0, (name, -fit.scores["neg_elbo_mc"], truth)
        point = {k: jnp.asarray(v[0]) for k, v in fit.draws.items()}
        assert set(point) == set(sites), name  # SLDSGuide.site_values: the model's own site names
        fitted_ll = float(jnp.sum(jax.jit(spec.pointwise_log_likelihood)(point, spec.train_args)))
        # and the likelihood of the training sequences (the prior is weak next to 150 steps)
        assert fitted_ll >= true_ll - 2.0, (name, fitted_ll, true_ll)
    # and the two land near one optimum of the same log joint (MAP-EM's 60 sweeps end ~2 nats short)
    assert abs(result["map_em"].scores["neg_elbo_mc"] - result["svi_delta"].scores["neg_elbo_mc"]) < 5.0


def test_the_table_has_a_finite_row_per_algorithm(map_fits):
    _, result = map_fits
    rows = result.table()
    assert [r["algorithm"] for r in rows] == ["map_em", "svi_delta"]
    for row in rows:
        for col in ("compile_s", "run_s", "loss_own", "neg_elbo_mc", "heldout_ll", "ade"):
            assert math.isfinite(row[col]), (row["algorithm"], col)
        assert row["compile_s"] > 0 and row["run_s"] > 0
        # held out: 3 sequences of 25 steps of a 2-D state with noise sd ~0.1: clearly positive
        assert row["heldout_ll"] > 20.0, row
    # two MAP fits of the same model predict about equally well
    assert abs(rows[0]["ade"] - rows[1]["ade"]) < 0.5 * max(rows[0]["ade"], rows[1]["ade"])


def test_forecast_ade_is_the_displacement_of_the_median_path_in_metres():
    # one state, x_t = x_{t-1} + b with (almost) no noise: a constant velocity; the predicted path
    # from a context is then exact, and a wrong drift b' errs by h |b' - b| at future step h
    model = MarginalARHMM(SLDS(1, 2, transitions=StationaryTransitions(), emissions=None, name="rslds"))
    steps, context = 8, 3
    drift = np.array([0.5, -0.2])
    start = np.array([[0.0, 0.0], [1.0, 2.0]])
    obs = jnp.asarray(start[:, None, :] + np.arange(steps)[None, :, None] * drift)  # [2, 8, 2]
    mask = jnp.ones((2, steps), bool)
    scale = jnp.array([3.0, 3.0])  # metres per unit

    def sites(b):
        params = TRUE._replace(
            log_init=jnp.zeros(1),
            trans_logits=jnp.zeros((1, 1)),
            R=jnp.zeros((1, 2)),
            r=jnp.zeros(1),
            init_mean=jnp.zeros((1, 2)),
            init_cov=jnp.eye(2)[None],
            A=jnp.eye(2)[None],
            b=jnp.asarray(b)[None],
            Q=1e-12 * jnp.eye(2)[None],
        )
        # ten copies of one draw: every call below then has one shape (one compilation), and the
        # pooled median of identical draws is that draw's
        return {k: jnp.repeat(v[None], 10, 0) for k, v in model.slds.site_values(params).items()}

    def ade(draws, valid=mask):
        return forecast_ade(model, draws, obs, valid, context, scale, forecast_samples=10)

    assert ade(sites(drift)) == pytest.approx(0.0, abs=1e-4)
    off = np.array([0.1, 0.0])
    h = np.arange(1, steps - context + 1)
    assert ade(sites(drift + off)) == pytest.approx(np.mean(h * 0.1 * 3.0), rel=1e-4)  # h |δ| metres
    # the median path: one explosive draw (x_t = 2 x_{t-1}) among ten changes nothing (the mean path
    # would be off by metres)
    mixed = sites(drift)
    mixed["rslds/dynamics/weights"] = mixed["rslds/dynamics/weights"].at[9, ..., :2].multiply(2.0)
    assert ade(mixed) == pytest.approx(0.0, abs=1e-4)
    # masked future steps are not scored: agent 1 ends after step 5
    per_agent = [np.mean(h * 0.3), np.mean(h[:3] * 0.3)]
    assert ade(sites(drift + off), mask.at[1, 6:].set(False)) == pytest.approx(np.mean(per_agent), rel=1e-4)


def test_cli_compare_rslds_writes_the_table(tmp_path, monkeypatch):
    # the CLI's own wiring (scenes -> comparison_data -> run_comparison -> files), with the algorithms
    # and their settings cut to what this test can afford (`navsds compare --model rslds` runs all
    # five): one algorithm, as the other rows run through the same wiring and the MAP fits run SVI
    seen = {}

    def small(model, train, test, **kwargs):
        seen.update(kwargs.get("model_options") or {})
        run = partial(run_comparison, cavi_steps=5, num_checkpoints=2, num_draws=100, num_elbo_particles=50)
        return run(model, train, test, ["map_em"], **kwargs)

    monkeypatch.setattr(compare, "run_comparison", small)
    out = tmp_path / "cmp"
    assert main(["compare", "--model", "rslds", "--scenes", "2", "--out", str(out)]) == 0
    with (out / "compare_rslds.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["algorithm"] for r in rows] == ["map_em"]
    for col in ("compile_s", "run_s", "loss_own", "neg_elbo_mc", "heldout_ll", "ade"):
        assert math.isfinite(float(rows[0][col])), col
    assert rows[0]["status"] == "ok" and 0.0 < float(rows[0]["ade"]) < 20.0  # metres over 8 s of walking
    # comparison_data's options reached the builder (the ADE in metres needs the state's scale)
    assert seen["num_states"] == 3 and len(seen["state_scale"]) == 4 and seen["recurrence_scale"] == 2.0
    md = (out / "compare_rslds.md").read_text()
    assert "## Inference comparison: rslds" in md and "| map_em |" in md
    assert (out / "compare_rslds_elbo.png").read_bytes()[:4] == b"\x89PNG"


def test_comparison_data_splits_subsamples_and_scales():
    from navsds.datasets.synthetic import generate_scenes

    scenes = generate_scenes(12, 0)
    (obs, mask), (test, test_mask), options = comparison_data(scenes, seed=0, agent_type="pedestrian")
    # 42 / 18 pedestrians in the split, a seeded 16 / 8 of them kept; every 10th step of 91
    assert obs.shape == (16, 10, 4) and test.shape == (8, 10, 4) and bool(mask.all()) and bool(test_mask.all())
    # scaled to unit RMS of the training positions and velocities; step 0 at the agent's origin
    assert float(jnp.sqrt(jnp.mean(obs[..., :2] ** 2))) == pytest.approx(1.0, rel=1e-3)
    assert float(jnp.sqrt(jnp.mean(obs[..., 2:] ** 2))) == pytest.approx(1.0, rel=1e-3)
    np.testing.assert_allclose(obs[:, 0, :2], 0.0, atol=1e-9)
    assert options["num_states"] == 3 and len(options["state_scale"]) == 4 and options["context"] == 2
    again = comparison_data(scenes, seed=0, agent_type="pedestrian")[0][0]
    np.testing.assert_array_equal(again, obs)  # seeded
    (everything, _), _, _ = comparison_data(scenes, seed=0, agent_type="pedestrian", max_train=None, stride=5)
    assert everything.shape == (42, 19, 4)
    with pytest.raises(ValueError, match="max_train"):
        comparison_data(scenes, seed=0, agent_type="pedestrian", max_train=0)


def test_bad_input_raises_value_error_naming_it(data):
    train, test = data
    with pytest.raises(ValueError, match="rslds: train"):
        rslds_spec(train[0])
    with pytest.raises(ValueError, match="rslds: test"):
        rslds_spec(train, test[..., :1])
    with pytest.raises(ValueError, match="not a prefix"):
        rslds_spec((train, jnp.ones((B, T), bool).at[0, 3].set(False)))
    with pytest.raises(ValueError, match="rslds: train: obs has a non-finite"):
        rslds_spec(train.at[1, 2, 0].set(jnp.nan))
    with pytest.raises(ValueError, match="num_states"):
        rslds_spec(train, num_states=0)
    with pytest.raises(ValueError, match="context"):
        rslds_spec(train, test, context=T)
    with pytest.raises(ValueError, match="state_scale"):
        rslds_spec(train, state_scale=(1.0, -1.0))
    # SLDSGuide has no variational Bayes over the parameters: no "cavi" row
    with pytest.raises(ValueError, match=r"'cavi'.*'rslds'"):
        run_comparison("rslds", train, algorithms=["cavi"])
    with pytest.raises(ValueError, match="variational-Bayes"):
        rslds_spec(train).cavi_guide(False)
    assert isinstance(rslds_spec(train).cavi_guide(True), SLDSGuide)
    with pytest.raises(ValueError, match="observed-state"):
        MarginalARHMM(SLDS(2, 2))
    model, ones = MarginalARHMM(slds()), jnp.ones(test.shape[:2], bool)
    draws = {k: v[None] for k, v in slds().site_values(TRUE).items()}
    with pytest.raises(ValueError, match="context"):
        forecast_ade(model, draws, test, ones, 0, jnp.ones(2))
    with pytest.raises(ValueError, match="mask: every sequence"):
        forecast_ade(model, draws, test, ones.at[0, 2].set(False), 3, jnp.ones(2))
