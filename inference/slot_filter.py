"""Assumed-density filtering (ADF) of the scene model's episode program, online, step by step.

The inference algorithm for :meth:`~navsds.models.scene.SceneModel.episode`: at every step the slots'
belief is predicted by their dynamics (the visibility regions' prior at t = 0), updated by the step's
CAVI (:mod:`navsds.inference.guides.slots`) and moment-matched back to one Gaussian per slot, which
the next step predicts from. The sum of the steps' ELBOs estimates the episode's log evidence: it is
exact where each step's posterior is what one Gaussian can hold (tested against the program's exact
evidence on tiny cases, and where it is not, the gap pinned). One jitted function of arrays:
:meth:`SlotFilter.run` scans a scene with ``lax.scan``, :meth:`SlotFilter.step` is the live 10 Hz loop.
``docs/models/occlusion.rst``, "Inference over the slots".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from navsds.inference.guides.slots import SlotsQState, initial_state, solve, step_terms
from navsds.models.association import SlotPrior
from navsds.models.scene import SceneInputs, SceneModel, StepInputs
from navsds.numerics.constants import is_possible


class SlotBelief(NamedTuple):
    """The filter's carry between steps.

    Attributes:
        prior: the posterior of the last step (its ``logit_exists``, Gaussian ``mean`` / ``cov`` given
            I = 1), i.e. the next step's prior before prediction.
        field: the last step's visibility field (for the next step's initialisation).
        initial: the t = 0 prior of the visibility regions (used instead of the prediction at the first step).
    """

    prior: SlotPrior
    field: Any
    initial: SlotPrior


class SlotFilterOutput(NamedTuple):
    """Per-step filtered beliefs over a scene of T steps (M slots, L observation slots, D state dims).
    One step's output (:meth:`SlotFilter.step`) is the same type without the leading [T].

    Attributes:
        p_exists: [T, M] Q(I_m = 1) after step t.
        mean: [T, M, 2] E_Q[H s_m | I_m = 1] (metres).
        cov: [T, M, 2, 2] Cov_Q[H s_m | I_m = 1].
        elbo: [T] the step's ELBO (lower bound on log p(o_t | o_{<t}) under the ADF prior; summed,
            the filter's estimate of the episode's log evidence).
        assoc: [T, L, M] Q(c_l = m).
        iterations: [T] CAVI sweeps run.
        state_mean: [T, M, D], state_cov: [T, M, D, D] the full state (velocity too, for D = 4).
        slot_valid: [T, M] bool, the slot has a region (padding slots never exist).
    """

    p_exists: jax.Array
    mean: jax.Array
    cov: jax.Array
    elbo: jax.Array
    assoc: jax.Array
    iterations: jax.Array
    state_mean: jax.Array
    state_cov: jax.Array
    slot_valid: jax.Array


@dataclass(frozen=True)
class SlotFilter:
    """ADF of ``model``'s episode, with the step's CAVI as the update (module docstring).

    Attributes:
        model: the scene model.
        max_iters: CAVI sweeps per step at most.
        tol: stop when the ELBO changes by less than ``tol * max(1, |ELBO|)`` (pedestrian part).
    """

    model: SceneModel
    max_iters: int = 50
    tol: float = 1e-6

    def check_input(self, inputs: SceneInputs | StepInputs) -> None:
        """Sizes (N, L) and finiteness, with clear errors, before anything is compiled."""
        self.model.check_inputs(inputs)

    def init(self, first: StepInputs) -> SlotBelief:
        """The belief before step 0: the prior of the visibility regions of ``first`` (step 0's inputs)."""
        prior = self.model.initial_prior(first)
        return SlotBelief(prior, self.model.visibility_field(first), prior)

    def predict(self, belief: SlotBelief) -> SlotPrior:
        """The next step's prior: the dynamics applied to the last posterior."""
        mean, cov = self.model.pedestrians.dynamics.predict(belief.prior.mean, belief.prior.cov)
        return SlotPrior(belief.prior.logit_exists, mean, 0.5 * (cov + jnp.swapaxes(cov, -1, -2)))

    def update(
        self, prior: SlotPrior, inputs: StepInputs, prev_field: Any
    ) -> tuple[SlotPrior, Any, SlotFilterOutput, SlotsQState]:
        """CAVI at one step from ``prior``: (posterior as a prior, this step's visibility field, output,
        state)."""
        terms = step_terms(self.model, inputs, prior, prev_field)
        sol = solve(terms, initial_state(terms), self.max_iters, self.tol)
        mean, cov = sol.posterior.mean, 0.5 * (sol.posterior.cov + jnp.swapaxes(sol.posterior.cov, -1, -2))
        out = SlotFilterOutput(
            jax.nn.sigmoid(sol.state.logit_exists),
            mean[:, :2],
            cov[:, :2, :2],
            sol.elbo,
            jnp.exp(sol.state.log_q_assoc),
            sol.iterations,
            mean,
            cov,
            is_possible(prior.logit_exists),
        )
        return SlotPrior(sol.state.logit_exists, mean, cov), terms.field, out, sol.state

    def step(
        self, belief: SlotBelief, inputs: StepInputs, first: bool | jax.Array = False
    ) -> tuple[SlotBelief, SlotFilterOutput]:
        """One online step: predict (the regions' prior instead when ``first``), then update."""
        predicted = self.predict(belief)
        prior = jax.tree_util.tree_map(lambda a, b: jnp.where(first, a, b), belief.initial, predicted)
        posterior_, field, out, _ = self.update(prior, inputs, belief.field)
        return SlotBelief(posterior_, field, belief.initial), out

    def run(self, inputs: SceneInputs) -> SlotFilterOutput:
        """Filter every step of ``inputs`` (one ``lax.scan``; jit it for repeated use)."""
        steps = inputs.steps()
        first = jax.tree_util.tree_map(lambda x: x[0], steps)
        belief = self.init(first)
        t_count = inputs.ego.shape[0]

        def body(b, xs):
            t, step_inputs = xs
            return self.step(b, step_inputs, t == 0)

        _, outs = jax.lax.scan(body, belief, (jnp.arange(t_count), steps))
        return outs

    def log_evidence(self, inputs: SceneInputs) -> jax.Array:
        """The filter's estimate of the episode's log evidence ``log p(o_{0:T-1})`` (a scalar): the sum of
        the steps' ELBOs (ego and object terms included), as :meth:`~navsds.models.scene.SceneModel.episode`
        scores the same observations."""
        return jnp.sum(self.run(inputs).elbo)
