"""The CAVI guide Q(I) Q(s | I): its belief is the exact enumerated posterior, its ELBO the log
evidence, and its closed-form ELBO matches numpyro's Monte Carlo estimate."""

import jax
import numpy as np
import pytest

from navsds.inference.cavi import CAVI
from navsds.inference.filtering import PedestrianFilter
from navsds.inference.guides.single_pedestrian import PedestrianGuide
from tests.models.test_pedestrian import enumerated_log_joint, tiny_case


@pytest.mark.usefixtures("fully_optimised")
@pytest.mark.parametrize("flag", [[0, 0, 0], [0, 1, 1]])
def test_cavi_belief_is_the_enumerated_posterior(flag):
    model, inputs = tiny_case(flag, obs_at=(6.0, -4.0))  # seen where the cell is visible
    guide = PedestrianGuide(model)
    result = CAVI(model, guide).run(jax.random.PRNGKey(0), 3, inputs, progress_bar=False)
    q_exists, mean, _ = guide.belief(result.state, inputs)
    log_joint = [enumerated_log_joint(model, inputs, float(i)) for i in (0, 1)]
    exact = 1.0 / (1.0 + np.exp(log_joint[0] - log_joint[1]))
    np.testing.assert_allclose(q_exists, exact, rtol=1e-9)
    assert (exact < 0.45) if sum(flag) == 0 else (exact > 0.9)  # the cases say something
    # the ELBO reaches the log evidence and never decreases
    np.testing.assert_allclose(-result.losses[-1], np.logaddexp(*log_joint), rtol=1e-10)
    assert np.all(np.diff(np.asarray(result.losses)) <= 1e-9)
    # and the online filter ends at the same belief (smoothed = filtered at the last step)
    belief = PedestrianFilter(model).run(inputs)
    np.testing.assert_allclose(belief.p_exists[-1], exact, rtol=1e-9)
    np.testing.assert_allclose(belief.mean[-1], mean[-1], rtol=1e-9)


def test_closed_form_elbo_matches_numpyro_monte_carlo():
    model, inputs = tiny_case([0, 1, 1])
    guide = PedestrianGuide(model)
    cavi = CAVI(model, guide)
    start = guide.init(jax.random.PRNGKey(0), inputs)  # not the optimum, so the estimate has variance
    closed = float(cavi.evaluate(start, inputs))
    estimate = float(cavi.monte_carlo_loss(jax.random.PRNGKey(1), start, inputs, num_particles=1000))
    assert abs(closed - estimate) < 0.05 * abs(closed)
    optimum = guide.update(start, inputs)
    np.testing.assert_allclose(cavi.monte_carlo_loss(jax.random.PRNGKey(2), optimum, inputs, num_particles=200),
                               cavi.evaluate(optimum, inputs), rtol=1e-8)  # exact posterior: zero variance
    assert float(cavi.evaluate(optimum, inputs)) < closed


def test_bad_input_is_refused_before_fitting():
    model, inputs = tiny_case([0, 0, 0])
    with pytest.raises(ValueError, match="flag"):
        PedestrianGuide(model).check_input(inputs._replace(flag=inputs.flag[:2]))
