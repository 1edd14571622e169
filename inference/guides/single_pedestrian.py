"""CAVI guide ``Q(I) Q(s_{0:T-1} | I)`` of :class:`~navsds.models.pedestrian.SinglePedestrian`.

``Q(s | I)`` is a chain on the model's grid, written as the prior chain reweighted by per-step
log-potentials: ``Q(s | I) ∝ p(s) prod_t exp(phi_t(I, s_t))``, so its marginals, entropy and normaliser
come from one forward-backward pass (:mod:`navsds.inference.filtering`). The coordinate updates are
the paper's:

- ``Q(s | I) ∝ p(s) exp(sum_t log p(o_t | I, s_t))``: the potentials become the observation
  log-likelihoods (the optimum of the ELBO in ``Q(s | I)`` for each I, whatever ``Q(I)``);
- ``Q(I) ∝ p(I) exp(E_{Q(s|I)}[log p(o, s | I)] + H[Q(s | I)])``.

The structured family holds the exact posterior on the grid, so one sweep reaches it and the ELBO
equals the log evidence ``log p(o)`` (a test checks it against enumeration with numpyro's
TraceEnum_ELBO). The ELBO includes the ego's dynamics term, so it is the same quantity numpyro's
Trace_ELBO estimates from :meth:`PedestrianGuide.bind`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist

from navsds.inference.filtering import FilterOutput, backward_smooth, forward_filter, separable_transition
from navsds.models.pedestrian import PedestrianInputs, SinglePedestrian
from navsds.models.submodel import submodel_scope


class PedestrianQState(NamedTuple):
    """Variational state.

    Attributes:
        log_q_exists: [2] log Q(I = 0), log Q(I = 1), normalised.
        potentials: [2, T, G] phi_t(I, s): Q(s | I) ∝ p(s) prod_t exp(phi_t(I, s_t)).
    """

    log_q_exists: jax.Array
    potentials: jax.Array


class ChainMoments(NamedTuple):
    """Per existence value: ``log_norm`` [2] log Z_phi, ``marginals`` [2, T, G] log Q(s_t | I)."""

    log_norm: jax.Array
    marginals: jax.Array


@dataclass(frozen=True)
class PedestrianGuide:
    """CAVI guide of :class:`SinglePedestrian` (module docstring); :meth:`bind` gives the numpyro guide."""

    model: SinglePedestrian

    # --- shared pieces ------------------------------------------------------------------------------

    def _shape(self) -> tuple[int, int]:
        return self.model.grid.shape

    def _forward(self):
        return separable_transition(*self.model.log_walk_kernels())

    def _adjoint(self):
        kx, ky = self.model.log_walk_kernels()
        return separable_transition(kx.T, ky.T)

    def log_prior_cells(self, inputs: PedestrianInputs) -> jax.Array:
        """[G] log p(s_0)."""
        visible0 = self.model.visible_cells(inputs.ego[:1], jax.tree_util.tree_map(lambda x: x[:1], inputs.occluders))
        return self.model.log_initial(visible0[0])

    def log_likelihoods(self, inputs: PedestrianInputs) -> jax.Array:
        """[2, T, G] log p(o_t | I, s_t)."""
        visible = self.model.visible_cells(inputs.ego, inputs.occluders)
        return jnp.swapaxes(self.model.cell_log_likelihoods(visible, inputs.flag, inputs.obs), 0, 1)

    def ego_log_density(self, inputs: PedestrianInputs) -> jax.Array:
        """log p(ego_{0:T-1} | actions): the ego's dynamics, the same under every (I, s)."""
        prev = jnp.concatenate([inputs.ego_init[None], inputs.ego[:-1]])
        mean = prev + inputs.ego_actions * self.model.dt
        return jnp.sum(dist.Normal(mean, self.model.ego_std).log_prob(inputs.ego))

    def chain_moments(self, potentials: jax.Array, log_prior: jax.Array) -> ChainMoments:
        """log Z and smoothed log marginals of Q(s | I) for ``potentials`` [2, T, G]."""
        nx, ny = self._shape()
        fwd, adj = self._forward(), self._adjoint()

        def one(phi):
            grid_phi = phi.reshape(phi.shape[0], nx, ny)
            out = forward_filter(log_prior.reshape(nx, ny), fwd, grid_phi)
            smooth = backward_smooth(FilterOutput(out.log_beliefs, out.log_normalisers), adj, grid_phi)
            return jnp.sum(out.log_normalisers), smooth.reshape(phi.shape)

        log_norm, marginals = jax.vmap(one)(potentials)
        return ChainMoments(log_norm, marginals)

    def _elbo_given_exists(self, state: PedestrianQState, inputs: PedestrianInputs) -> jax.Array:
        """[2] E_{Q(s|I)}[log p(o | I, s)] - KL(Q(s | I) || p(s)), for I = 0, 1."""
        lik = self.log_likelihoods(inputs)
        moments = self.chain_moments(state.potentials, self.log_prior_cells(inputs))
        q = jnp.exp(moments.marginals)
        # KL(Q || p) = E_Q[sum phi] - log Z_phi; cells Q gives no mass contribute 0 (never 0 * -inf)
        expected = jnp.sum(jnp.where(q > 0, q * (lik - state.potentials), 0.0), axis=(1, 2))
        return expected + moments.log_norm

    # --- CAVI protocol --------------------------------------------------------------------------------

    def init(self, rng_key: jax.Array, inputs: PedestrianInputs) -> PedestrianQState:
        """Q(s | I) = the prior chain, Q(I) = the prior (``rng_key`` is unused: the start is deterministic)."""
        del rng_key
        t = inputs.ego.shape[0]
        dtype = inputs.ego.dtype
        log_q = jnp.log(jnp.array([1.0 - self.model.prior_exists, self.model.prior_exists], dtype))
        return PedestrianQState(log_q, jnp.zeros((2, t, self.model.grid.size), dtype))

    def update(self, state: PedestrianQState, inputs: PedestrianInputs) -> PedestrianQState:
        """One sweep: Q(s | I), then Q(I)."""
        state = state._replace(potentials=self.log_likelihoods(inputs))
        log_prior_i = jnp.log(jnp.array([1.0 - self.model.prior_exists, self.model.prior_exists], inputs.ego.dtype))
        logits = log_prior_i + self._elbo_given_exists(state, inputs)
        return state._replace(log_q_exists=logits - jax.nn.logsumexp(logits))

    def elbo(self, state: PedestrianQState, inputs: PedestrianInputs) -> jax.Array:
        """The exact ELBO of ``state`` (equal to log p(o) at the optimum)."""
        log_prior_i = jnp.log(jnp.array([1.0 - self.model.prior_exists, self.model.prior_exists], inputs.ego.dtype))
        q_i = jnp.exp(state.log_q_exists)
        per_i = log_prior_i + self._elbo_given_exists(state, inputs) - state.log_q_exists
        return jnp.sum(jnp.where(q_i > 0, q_i * per_i, 0.0)) + self.ego_log_density(inputs)

    def check_input(self, inputs: PedestrianInputs) -> None:
        """Clear errors before fitting: shapes and non-finite values."""
        t = inputs.ego.shape[0]
        for field, arr, shape in (("ego", inputs.ego, (t, 2)), ("ego_actions", inputs.ego_actions, (t, 2)),
                                  ("flag", inputs.flag, (t,)), ("obs", inputs.obs, (t, 2)),
                                  ("ego_init", inputs.ego_init, (2,))):
            if jnp.shape(arr) != shape:
                raise ValueError(f"PedestrianInputs.{field} has shape {jnp.shape(arr)}, expected {shape}")
            if not bool(jnp.all(jnp.isfinite(arr))):
                raise ValueError(f"PedestrianInputs.{field} has a non-finite value")

    # --- summaries ------------------------------------------------------------------------------------

    def belief(self, state: PedestrianQState, inputs: PedestrianInputs) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(Q(I = 1), mean [T, 2], cov [T, 2, 2] of the smoothed Q(s_t | I = 1))."""
        moments = self.chain_moments(state.potentials, self.log_prior_cells(inputs))
        points = jnp.asarray(self.model.grid.points, inputs.ego.dtype)
        w = jnp.exp(moments.marginals[1])  # [T, G]
        mean = w @ points
        centred = points[None] - mean[:, None]
        cov = jnp.einsum("tg,tgi,tgj->tij", w, centred, centred)
        return jnp.exp(state.log_q_exists[1]), mean, cov

    # --- the numpyro guide ----------------------------------------------------------------------------

    def bind(self, state: PedestrianQState):
        """A numpyro guide sampling ``exists`` from Q(I) and the cells from Q(s | I) (forward sampling
        of the chain with its backward messages)."""
        model = self.model
        nx, ny = model.grid.shape
        log_k = model.log_transition_matrix()  # [G, G]
        adj = self._adjoint()

        def guide(inputs: PedestrianInputs, observed: bool = True, exists=None):
            t_count = inputs.ego.shape[0]
            log_prior = self.log_prior_cells(inputs)

            def backward(phi):  # [T, G] -> [T, G] log beta_t (unnormalised)
                def body(log_beta, p):
                    prev = adj((log_beta + p).reshape(nx, ny)).reshape(-1)
                    return prev - jnp.max(prev), prev - jnp.max(prev)

                last = jnp.zeros(phi.shape[1], phi.dtype)
                _, betas = jax.lax.scan(body, last, phi[1:], reverse=True)
                return jnp.concatenate([betas, last[None]])

            betas = jax.vmap(backward)(state.potentials)  # [2, T, G]
            with submodel_scope(model.name):
                i = numpyro.sample("exists", dist.Bernoulli(probs=jnp.exp(state.log_q_exists[1])))
                i = jnp.asarray(i, jnp.int32)
                phi, beta = state.potentials[i], betas[i]
                cell = None
                for t in range(t_count):
                    base = log_prior if cell is None else log_k[cell]
                    cell = numpyro.sample(f"cell_{t}", dist.Categorical(logits=base + phi[t] + beta[t]))

        return guide
