"""Fitting an rSLDS without the evaluation layer (navsds.inference.slds_fit): the fit is CAVI on the
scaled data, its forecasts are the model's in the data's units, the kinematic state and its scale,
bad input, and a user's whole fit-and-forecast run that never imports navsds.evaluation."""

import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from navsds.inference.cavi import CAVI
from navsds.inference.forecast import predict
from navsds.inference.guides.laplace_em import SLDSGuide
from navsds.inference.slds_fit import fit_kinematic_slds, fit_slds, kinematic_scale, kinematic_state
from navsds.models.slds import SLDS
from navsds.models.slds_transitions import RecurrentOnlyTransitions

REPO = Path(__file__).resolve().parents[2]


def walks(seed=0, num_agents=6, num_steps=20):
    """Tracks of agents walking at about 1.3 m/s with a slowly turning heading (positions metres,
    velocities m/s, 10 Hz)."""
    rng = np.random.default_rng(seed)
    heading = np.cumsum(0.05 * rng.normal(size=(num_agents, num_steps)), axis=1)
    speed = 1.3 + 0.1 * rng.normal(size=(num_agents, 1))
    velocities = speed[..., None] * np.stack([np.cos(heading), np.sin(heading)], -1)
    positions = np.cumsum(0.1 * velocities, axis=1)
    return SimpleNamespace(positions=positions, velocities=velocities)


def test_the_kinematic_state_and_its_scale():
    tracks = walks()
    state = kinematic_state(tracks)
    np.testing.assert_array_equal(state, np.concatenate([tracks.positions, tracks.velocities], -1))
    scale = kinematic_scale(state)
    # one scale for both position axes and one for both velocity axes: unit RMS after dividing
    assert scale[0] == scale[1] and scale[2] == scale[3]
    np.testing.assert_allclose(np.sqrt(np.mean((state[..., :2] / scale[:2]) ** 2)), 1.0, rtol=1e-5)
    np.testing.assert_allclose(np.sqrt(np.mean((state[..., 2:] / scale[2:]) ** 2)), 1.0, rtol=1e-5)


def test_a_fit_is_cavi_on_the_scaled_data_and_forecasts_in_the_datas_units():
    state = kinematic_state(walks())
    scale = kinematic_scale(state)
    guide = SLDSGuide(SLDS(2, 4, transitions=RecurrentOnlyTransitions(), emissions=None), init_arhmm_iters=3)
    key = jax.random.PRNGKey(0)
    fitted = fit_slds(key, guide, state, scale, num_sweeps=3, progress_bar=False)
    direct = CAVI(guide.model, guide).run(key, 3, jnp.asarray(state / scale), progress_bar=False).state.params
    for got, want in zip(fitted.params, direct, strict=True):
        if want is not None:
            np.testing.assert_array_equal(got, want)
    assert fitted.model is guide.model and fitted.scale.shape == (4,)
    futures = fitted.forecast(jax.random.PRNGKey(1), state[:, :5], 4, num_samples=7)
    scaled = predict(jax.random.PRNGKey(1), guide, fitted.params, jnp.asarray(state[:, :5] / scale), 4, num_samples=7)
    assert futures.shape == (6, 7, 4, 4)
    np.testing.assert_allclose(futures, scaled * scale, rtol=1e-12)
    # and they start where the agents are: within a step or two of walking from the last context step
    step = np.linalg.norm(np.asarray(futures[:, :, 0, :2]) - state[:, None, 4, :2], axis=-1)
    assert np.median(step) < 0.5


def test_a_kinematic_fit_is_the_fit_of_the_scaled_kinematic_state():
    tracks = walks(1)
    key = jax.random.PRNGKey(2)
    fitted = fit_kinematic_slds(key, tracks, num_states=2, num_sweeps=2, init_restarts=1, progress_bar=False)
    assert fitted.model == SLDS(2, 4, 4, emissions=None)  # recurrent transitions, the observed state
    assert fitted.guide.lbfgs_steps == 3 and fitted.guide.init_arhmm_iters == 10
    state = kinematic_state(tracks)
    again = fit_slds(key, fitted.guide, state, kinematic_scale(state), num_sweeps=2, progress_bar=False)
    np.testing.assert_array_equal(fitted.scale, kinematic_scale(state))
    np.testing.assert_array_equal(fitted.params.A, again.params.A)


def test_bad_input_is_refused_naming_it():
    state = kinematic_state(walks())
    guide = SLDSGuide(SLDS(2, 4, emissions=None))
    with pytest.raises(ValueError, match="scale must be 4 positive finite numbers"):
        fit_slds(jax.random.PRNGKey(0), guide, state, np.array([1.0, 1.0, 0.0, 1.0]), num_sweeps=1)
    with pytest.raises(ValueError, match="scale must be 4"):
        fit_slds(jax.random.PRNGKey(0), guide, state, np.ones(3), num_sweeps=1)
    bad = state.copy()
    bad[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite value in sequence 1 at step 2"):
        fit_slds(jax.random.PRNGKey(0), guide, bad, num_sweeps=1)


@pytest.mark.slow
def test_a_user_fits_and_forecasts_without_importing_evaluation():
    code = (
        "import sys, jax, numpy as np\n"
        "from navsds.datasets.selection import egocentric_selection, select_trajectories\n"
        "from navsds.datasets.synthetic import generate_scenes\n"
        "from navsds.inference.slds_fit import fit_kinematic_slds, kinematic_state\n"
        "tracks, _ = egocentric_selection(select_trajectories(generate_scenes(2, 0), 'pedestrian', steps=30))\n"
        "fit = fit_kinematic_slds(jax.random.PRNGKey(0), tracks, num_states=2, num_sweeps=2, init_restarts=1,\n"
        "                         progress_bar=False)\n"
        "futures = fit.forecast(jax.random.PRNGKey(1), kinematic_state(tracks)[:, :10], 5, num_samples=3)\n"
        "assert futures.shape[1:] == (3, 5, 4) and np.isfinite(np.asarray(futures)).all()\n"
        "print(sorted(m for m in sys.modules if m.startswith('navsds.evaluation')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, cwd=REPO)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]"
