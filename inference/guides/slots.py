"""CAVI guide of one step of :class:`~navsds.models.scene.SceneModel`: the paper's structured posterior
``prod_m Q(I_m) Q(z_m, s_m | I_m) prod_l Q(c_l)``.

Every coordinate update is closed form given two stated approximations of the visibility, the
model's only non-conjugate part (A1: a report's visibility is read at the report; A2: a missed
detection's at each component's node, or A2': averaged over the component), which the visibility
protocol answers (:meth:`~navsds.models.visibility.Visibility.detection_probability`: an indicator or
a probability). :func:`solve` starts as the paper does and sweeps until the ELBO settles; the ELBO
never decreases. The family, the updates and the start: ``docs/models/occlusion.rst``, "Inference
over the slots".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from jax.scipy.special import xlogy

from navsds.models.association import SlotPrior
from navsds.models.scene import SceneModel, StepInputs
from navsds.models.submodel import submodel_scope
from navsds.models.visibility import Visibility
from navsds.numerics.constants import IMPOSSIBLE, LOG_2PI
from navsds.numerics.quadrature import gauss_hermite
from navsds.numerics.small_linalg import chol2, inv2


class StepTerms(NamedTuple):
    """Everything a step's CAVI needs, computed once per step (shapes: M slots, K components,
    D state dims, L observation slots).

    Attributes:
        log_exists: [M, 2] log p(I_m = 0), log p(I_m = 1).
        nodes: [M, K, D] component means x_mk. log_w: [M, K] log weights. comp_cov: [M, D, D] R_m.
        node_visible: [M, K] the visibility of component k: bool v(H x_mk) (A2), or float f_mk, the
            detection probability at the node (a probabilistic visibility) or, with ``visibility_points``
            n > 1, its Gauss-Hermite average over the component (A2').
        node_stayed_hidden: [M, K] bool, hidden now and at the previous step (the initialisation).
        obs: [L, 2] reports y_l.
        detect: [L] float a_l: flagged, times the report's detection probability (A1).
        miss: [L] float 1 - f_l.
        detect_gain: [L] log p_d - log(p_fa kappa(y_l)) - log(2 pi sigma^2).
        baseline: [L] log-likelihood of slot l under "nothing detectable": flagged, a false alarm
            ``log p_fa kappa(y_l)``; unflagged, ``log(1 - p_fa) + log N(y_l; padding, sigma^2)``.
        miss_gain: scalar log(1 - p_d) - log(1 - p_fa).
        obs_var: scalar sigma^2 (m^2).
        constant: scalar log density of the ego and object sites.
        field: the step's visibility field (the next step's initialisation reads it).
    """

    log_exists: jax.Array
    nodes: jax.Array
    log_w: jax.Array
    comp_cov: jax.Array
    node_visible: jax.Array
    node_stayed_hidden: jax.Array
    obs: jax.Array
    detect: jax.Array
    miss: jax.Array
    detect_gain: jax.Array
    baseline: jax.Array
    miss_gain: jax.Array
    obs_var: jax.Array
    constant: jax.Array
    field: Any


class SlotsQState(NamedTuple):
    """Variational state of one step.

    Attributes:
        logit_exists: [M] log-odds of Q(I_m = 1).
        log_q_comp: [M, K] log Q(z_m = k | I_m = 1), normalised.
        weight: [M] W_m >= 0, the pseudo-observation's precision multiplier.
        target: [M, 2] ybar_m (metres).
        log_q_assoc: [L, M] log Q(c_l = m), normalised over m.
    """

    logit_exists: jax.Array
    log_q_comp: jax.Array
    weight: jax.Array
    target: jax.Array
    log_q_assoc: jax.Array


class SlotPosterior(NamedTuple):
    """Q(s_m | I_m = 1) in detail: ``comp_mean`` [M, K, D], ``comp_cov`` [M, D, D] (shared over k),
    ``log_norm`` [M, K] (log of each component's tilt normaliser), ``mean`` [M, D], ``cov`` [M, D, D]
    (the mixture's moments), ``visible`` [M] (E_Q[v] under A2)."""

    comp_mean: jax.Array
    comp_cov: jax.Array
    log_norm: jax.Array
    mean: jax.Array
    cov: jax.Array
    visible: jax.Array


def _quad2(x: jax.Array, a: jax.Array) -> jax.Array:
    """[...] x^T a x for x [..., 2] and symmetric a [..., 2, 2] (broadcasting), written out."""
    return a[..., 0, 0] * x[..., 0] ** 2 + 2 * a[..., 0, 1] * x[..., 0] * x[..., 1] + a[..., 1, 1] * x[..., 1] ** 2


def _log_pair(logit: jax.Array) -> jax.Array:
    """[..., 2] (log(1 - p), log p) of log-odds ``logit`` [...], without saturating."""
    return jnp.stack([-jax.nn.softplus(logit), -jax.nn.softplus(-logit)], -1)


def step_terms(model: SceneModel, inputs: StepInputs, prior: SlotPrior, prev_field: Any = None) -> StepTerms:
    """The :class:`StepTerms` of ``inputs`` under ``prior``; ``prev_field`` (the previous step's
    visibility field, default this step's) sets the initialisation."""
    slots, pda = model.pedestrians, model.pedestrians.association
    vis = slots.visibility
    field = model.visibility_field(inputs)
    comps = slots.components(prior, inputs.boxes, inputs.box_observed)
    m, k = comps.log_w.shape
    # every node and report against this step's field in one query, the nodes against the previous one's
    points = jnp.concatenate([comps.nodes[..., :2].reshape(-1, 2), inputs.obs])
    detect = vis.detection_probability(field, points)
    hidden_now = vis.hidden(field, points)[: m * k].reshape(m, k)
    hidden_prev = hidden_now if prev_field is None else vis.hidden(prev_field, points[: m * k]).reshape(m, k)
    visible = detect[: m * k].reshape(m, k)
    if slots.visibility_points > 1:
        visible = _visible_fraction(
            vis, field, comps.nodes[..., :2], comps.comp_cov[:, :2, :2], slots.visibility_points
        )
    dtype = inputs.obs.dtype
    flag = jnp.asarray(inputs.flag, dtype)
    var = pda.obs_std**2
    log_clutter = pda.clutter_log_density(inputs.obs, inputs.ego)
    pad = dist.Normal(pda.padding, pda.obs_std).log_prob(inputs.obs).sum(-1)
    detect_gain = np.log(pda.p_detect) - np.log(pda.p_false) - log_clutter - np.log(2 * np.pi * var)
    baseline = jnp.where(flag > 0, np.log(pda.p_false) + log_clutter, np.log1p(-pda.p_false) + pad)
    return StepTerms(
        log_exists=_log_pair(prior.logit_exists),
        nodes=comps.nodes,
        log_w=comps.log_w,
        comp_cov=comps.comp_cov,
        node_visible=visible,
        node_stayed_hidden=hidden_now & hidden_prev,
        obs=inputs.obs,
        detect=flag * detect[m * k :].astype(dtype),
        miss=1.0 - flag,
        detect_gain=detect_gain,
        baseline=baseline,
        miss_gain=jnp.asarray(np.log1p(-pda.p_detect) - np.log1p(-pda.p_false), dtype),
        obs_var=jnp.asarray(var, dtype),
        constant=model.constant_log_density(inputs),
        field=field,
    )


def _visible_fraction(
    vis: Visibility, field: Any, nodes: jax.Array, comp_cov: jax.Array, points_per_axis: int
) -> jax.Array:
    """[M, K] the share of each component ``N(nodes [M, K, 2], comp_cov [M, 2, 2])`` the ego would detect,
    by a ``points_per_axis``^2 Gauss-Hermite rule of the component itself (A2'): the visibility of a
    component whose nodes straddle a shadow's edge, which A2 reads at its centre only. A singular
    ``comp_cov`` (spread = 1) puts every point on the node: A2."""
    xi, log_w = gauss_hermite(points_per_axis)
    chol = chol2(comp_cov + 1e-12 * jnp.eye(2, dtype=comp_cov.dtype))  # [M, 2, 2]
    offsets = jnp.sum(chol[:, None, :, :] * jnp.asarray(xi, nodes.dtype)[None, :, None, :], -1)  # [M, J, 2]
    points = nodes[:, :, None, :] + offsets[:, None, :, :]  # [M, K, J, 2]
    m, k, j = points.shape[:3]
    detected = vis.detection_probability(field, points.reshape(-1, 2)).reshape(m, k, j)
    return jnp.sum(jnp.exp(jnp.asarray(log_w, nodes.dtype)) * detected, -1)


def _log_miss_factor(visible: jax.Array, beta: jax.Array) -> jax.Array:
    """log E[exp(v beta)] for v ~ Bernoulli(``visible``): ``log(1 - f + f e^beta)``, stable for f in
    {0, 1} and very negative beta; exactly ``v beta`` for a bool ``visible`` (A2)."""
    if visible.dtype == jnp.bool_:
        return jnp.where(visible, beta, 0.0)
    return jnp.logaddexp(jnp.log1p(-visible), jnp.log(visible) + beta)


def _visible_given_miss(visible: jax.Array, beta: jax.Array) -> jax.Array:
    """P(v = 1) after the tilt exp(v beta): ``f e^beta / (1 - f + f e^beta)`` (v itself for a bool
    ``visible``, A2)."""
    if visible.dtype == jnp.bool_:
        return jnp.broadcast_to(visible, jnp.broadcast_shapes(visible.shape, beta.shape)).astype(beta.dtype)
    return jnp.exp(jnp.log(visible) + beta - _log_miss_factor(visible, beta))


def _binary_kl(q: jax.Array, p: jax.Array) -> jax.Array:
    """KL(Bernoulli(q) || Bernoulli(p)), 0 where q = p in {0, 1}."""
    return xlogy(q, q) - xlogy(q, p) + xlogy(1 - q, 1 - q) - xlogy(1 - q, 1 - p)


def _miss_beta(terms: StepTerms, log_q_assoc: jax.Array) -> jax.Array:
    """[M] beta_m = log((1 - p_d) / (1 - p_fa)) E_Q[number of unflagged slots l with c_l = m]."""
    return terms.miss_gain * (jnp.exp(log_q_assoc).T @ terms.miss)


def _components(terms: StepTerms, weight: jax.Array, target: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(comp_mean [M, K, D], comp_cov [M, D, D], log_norm [M, K]): a Kalman update of every
    component by the pseudo-observation ``target`` [M, 2] with noise ``sigma^2 / weight`` [M]
    (written so that W = 0 and a singular R are fine), and log of each tilt's normaliser."""
    r = terms.comp_cov  # [M, D, D]
    w = weight[:, None, None]
    eye = jnp.eye(2, dtype=r.dtype)
    s = terms.obs_var * eye + w * r[:, :2, :2]  # [M, 2, 2]
    s_inv, det = inv2(s)
    # broadcast-and-sum throughout, not einsum / matmul: XLA's CPU dot for batches of 2 x 2 and
    # D x 2 matrices costs far more than the flops
    gain = w * jnp.sum(r[:, :, :2, None] * s_inv[:, None, :, :], -2)  # [M, D, 2] = W R H^T S^-1
    innov = target[:, None, :] - terms.nodes[..., :2]  # [M, K, 2]
    comp_mean = terms.nodes + jnp.sum(gain[:, None, :, :] * innov[:, :, None, :], -1)
    comp_cov = r - jnp.sum(gain[:, :, :, None] * r[:, None, :2, :], -2)
    logdet = jnp.log(det) - 2 * jnp.log(terms.obs_var)
    log_norm = -0.5 * logdet[:, None] - 0.5 * weight[:, None] * _quad2(innov, s_inv[:, None])
    return comp_mean, comp_cov, log_norm


def _mixture(comp_mean: jax.Array, comp_cov: jax.Array, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(mean [M, D], cov [M, D, D]) of the mixture with weights ``q`` [M, K]."""
    mean = jnp.sum(q[..., None] * comp_mean, 1)
    centred = comp_mean - mean[:, None]
    cov = comp_cov + jnp.sum(q[..., None, None] * centred[..., :, None] * centred[..., None, :], 1)
    return mean, cov


def _posterior(
    terms: StepTerms, comps: tuple[jax.Array, jax.Array, jax.Array], log_q_comp: jax.Array, beta: jax.Array
) -> SlotPosterior:
    q = jnp.exp(log_q_comp)
    mean, cov = _mixture(comps[0], comps[1], q)
    visible = jnp.sum(q * _visible_given_miss(terms.node_visible, beta[:, None]), axis=1)
    return SlotPosterior(*comps, mean, cov, visible)


def posterior(terms: StepTerms, state: SlotsQState) -> SlotPosterior:
    """Q(s_m | I_m = 1) of ``state``: every component's Kalman update and the mixture's moments."""
    beta = _miss_beta(terms, state.log_q_assoc)
    return _posterior(terms, _components(terms, state.weight, state.target), state.log_q_comp, beta)


def expected_gain(terms: StepTerms, post: SlotPosterior) -> jax.Array:
    """[L, M] E[Delta_l(z_m, s_m) | I_m = 1]: the expected log-likelihood ratio of slot m explaining
    observation slot l against "nothing detectable there"."""
    pos_mean = post.mean[:, :2]
    trace = jnp.trace(post.cov[:, :2, :2], axis1=-2, axis2=-1)
    sq = jnp.sum((terms.obs[:, None, :] - pos_mean[None]) ** 2, -1)  # [L, M]
    hit = terms.detect[:, None] * (terms.detect_gain[:, None] - (sq + trace[None]) / (2 * terms.obs_var))
    return hit + terms.miss[:, None] * post.visible[None] * terms.miss_gain


def association_logits(terms: StepTerms, state: SlotsQState, post: SlotPosterior | None = None) -> jax.Array:
    """[L, M] the optimal log Q(c_l = m) given the slots' beliefs (``post``: ``posterior(terms, state)``)."""
    post = posterior(terms, state) if post is None else post
    gain = jax.nn.sigmoid(state.logit_exists)[None] * expected_gain(terms, post)
    return gain - jax.nn.logsumexp(gain, axis=1, keepdims=True)


def block_update(
    terms: StepTerms, state: SlotsQState, log_q_assoc: jax.Array
) -> tuple[SlotsQState, jax.Array, SlotPosterior]:
    """The optimal (I_m, z_m, s_m) blocks given Q(c) = exp(``log_q_assoc`` [L, M]): the new state,
    its ELBO (the slots' log normalisers plus the association terms) and its posterior."""
    r = jnp.exp(log_q_assoc)
    m = r.shape[1]
    ra = r * terms.detect[:, None]  # [L, M] weight of report l on slot m
    weight = jnp.sum(ra, 0)
    target = (ra.T @ terms.obs) / jnp.maximum(weight, 1e-30)[:, None]
    resid = jnp.sum(ra * jnp.sum((terms.obs[:, None, :] - target[None]) ** 2, -1), 0)
    alpha = ra.T @ terms.detect_gain - resid / (2 * terms.obs_var)  # [M]
    beta = _miss_beta(terms, log_q_assoc)  # [M]
    comps = _components(terms, weight, target)
    log_z = terms.log_w + _log_miss_factor(terms.node_visible, beta[:, None]) + alpha[:, None] + comps[2]  # [M, K]
    log_z1 = jax.nn.logsumexp(log_z, axis=1)
    log_q_comp = log_z - log_z1[:, None]
    logit = terms.log_exists[:, 1] - terms.log_exists[:, 0] + log_z1
    slot_elbo = jnp.logaddexp(terms.log_exists[:, 0], terms.log_exists[:, 1] + log_z1)
    assoc_elbo = -jnp.sum(xlogy(r, r)) - jnp.sum(r) * np.log(m) + jnp.sum(terms.baseline)
    value = jnp.sum(slot_elbo) + assoc_elbo + terms.constant
    new = SlotsQState(logit, log_q_comp, weight, target, log_q_assoc)
    return new, value, _posterior(terms, comps, log_q_comp, beta)


def sweep(
    terms: StepTerms, state: SlotsQState, post: SlotPosterior | None = None
) -> tuple[SlotsQState, jax.Array, SlotPosterior]:
    """One CAVI sweep (Q(c), then the slot blocks): the new state, the ELBO after it, its posterior."""
    return block_update(terms, state, association_logits(terms, state, post))


def elbo(terms: StepTerms, state: SlotsQState) -> jax.Array:
    """The ELBO of any state of the family (not only a post-sweep one)."""
    rho = jax.nn.sigmoid(state.logit_exists)
    log_rho = _log_pair(state.logit_exists)
    post = posterior(terms, state)
    q = jnp.exp(state.log_q_comp)
    # KL(Q(s | z, I = 1) || p(s | z)) = E_Q[phi] - log Z_phi for the tilt phi = -W |H s - ybar|^2 / (2 sigma^2)
    sq = jnp.sum((post.comp_mean[..., :2] - state.target[:, None]) ** 2, -1)
    trace = jnp.trace(post.comp_cov[:, :2, :2], axis1=-2, axis2=-1)
    kl_s = -state.weight[:, None] * (sq + trace[:, None]) / (2 * terms.obs_var) - post.log_norm
    kl_z = jnp.sum(jnp.where(q > 0, q * (state.log_q_comp - terms.log_w), 0.0), 1)
    # A2': within component k, v is a Bernoulli(f_mk) latent with the tilted Q(v) (0 under A2)
    beta = _miss_beta(terms, state.log_q_assoc)
    if terms.node_visible.dtype != jnp.bool_:
        kl_v = _binary_kl(_visible_given_miss(terms.node_visible, beta[:, None]), terms.node_visible)
        kl_z = kl_z + jnp.sum(q * kl_v, 1)
    slot = (1 - rho) * (terms.log_exists[:, 0] - log_rho[..., 0]) + rho * (terms.log_exists[:, 1] - log_rho[..., 1])
    slot = slot - rho * (kl_z + jnp.sum(q * kl_s, 1))
    r = jnp.exp(state.log_q_assoc)
    m = r.shape[1]
    assoc = -jnp.sum(xlogy(r, r)) - jnp.sum(r) * np.log(m) + jnp.sum(terms.baseline)
    assoc = assoc + jnp.sum(r * rho[None] * expected_gain(terms, post))
    return jnp.sum(slot) + assoc + terms.constant


def initial_state(terms: StepTerms) -> SlotsQState:
    """The paper's start: Q(z_m | I_m = 1) on the components that stayed hidden (all of them when
    none did), Q(I_m) the prior, no pseudo-observation, Q(c) uniform."""
    m = terms.log_w.shape[0]
    keep = jnp.where(terms.node_stayed_hidden, terms.log_w, IMPOSSIBLE)
    none = jnp.all(~terms.node_stayed_hidden | (terms.log_w <= 0.5 * IMPOSSIBLE), axis=1, keepdims=True)
    log_q = jnp.where(none, terms.log_w, keep)
    log_q = log_q - jax.nn.logsumexp(log_q, axis=1, keepdims=True)
    dtype = terms.obs.dtype
    l_slots = terms.obs.shape[0]
    return SlotsQState(
        terms.log_exists[:, 1] - terms.log_exists[:, 0],
        log_q,
        jnp.zeros(m, dtype),
        jnp.zeros((m, 2), dtype),
        jnp.full((l_slots, m), -np.log(m), dtype),
    )


def initial_association(terms: StepTerms, state: SlotsQState) -> jax.Array:
    """[L, M] the start of Q(c): PDA gating, each report in turn.

    Unflagged slots get ``Q(c_l = m) ∝ (1 - rho_m) + rho_m E_{Q0}[exp Delta_l]`` under the start's
    Q(z) (the missed-detection term). The flagged, visible reports are gated one after the other
    (flagged-first order, a ``while_loop`` over as many as there are): report l against the slots'
    current single-Gaussian beliefs, ``Q(c_l = m) ∝ (1 - rho_m) + rho_m p_d N(y_l; H mu_m, H Sigma_m H^T +
    sigma^2) / (p_fa kappa(y_l))``, after which every slot's belief is the mixture of "it explained
    report l" (a Kalman update, weight Q(c_l = m)) and "it did not", moment-matched. So a slot that
    explains one report no longer attracts the next: two pedestrians stepping out of one region
    take two slots. A report that favours no slot (``E_{Q0}[exp Delta_l] < 1``: far from all of them,
    e.g. a pedestrian that appears outside every region) gets the mean-field row ``rho_m log E[exp
    Delta_l]`` instead, so it goes where explaining it costs least (a padding slot: "nothing"); with
    PDA's ``(1 - rho_m)`` share the slot blocks, which charge ``Q(c_l = m)`` as if ``I_m = 1``, would
    pay ``d^2 / (2 sigma^2)`` nats for it and every slot's existence would collapse.

    Why not start with the mean-field update: ``E_Q[log N(y; H s, sigma^2)]`` charges a broad Q(s)
    about ``tr(Cov) / (2 sigma^2)`` nats (800 for a 2 m wide slot and a 5 cm sigma), so from a broad
    start no report would go to the slot it came from, nor a second report to a second, broad slot;
    ``log E_Q[N]`` (the gate) does not."""
    var = terms.obs_var
    eye = jnp.eye(2, dtype=terms.obs.dtype)
    miss = jax.nn.logsumexp(state.log_q_comp + _log_miss_factor(terms.node_visible, terms.miss_gain), axis=-1)  # [M]
    log_pair = _log_pair(state.logit_exists)
    miss_logits = jnp.logaddexp(log_pair[:, 0], log_pair[:, 1] + miss)
    logits = jnp.where(terms.miss[:, None] > 0, miss_logits[None], 0.0)  # flagged rows: filled below
    # The slots' prior, each Gaussian sum as one Gaussian: [M] work per report, not [M, K].
    mean, cov = _mixture(terms.nodes[..., :2], terms.comp_cov[:, :2, :2], jnp.exp(terms.log_w))
    order = jnp.argsort(1.0 - terms.detect, stable=True)
    count = jnp.sum(terms.detect > 0)

    def body(carry):
        i, logits, logit, mean, cov = carry
        l_slot = order[i]
        y = terms.obs[l_slot]
        s_inv, det = inv2(cov + var * eye)
        diff = y[None] - mean
        log_n = -0.5 * _quad2(diff, s_inv) - LOG_2PI - 0.5 * jnp.log(det)
        log_e = terms.detect_gain[l_slot] + np.log(2 * np.pi) + jnp.log(var) + log_n  # [M]
        pair = _log_pair(logit)
        # PDA where the report favours the slot (log_e > 0); where it does not, the mean-field row
        # rho_m log_e (continuous at log_e = 0): the slot blocks charge Q(c_l = m) as if I_m = 1, so
        # PDA's (1 - rho_m) share would make a report far from every slot kill them all
        pda_row = jnp.logaddexp(pair[:, 0], pair[:, 1] + log_e)
        row = jnp.where(log_e > 0, pda_row, jax.nn.sigmoid(logit) * log_e)
        log_q = row - jax.nn.logsumexp(row)
        # the slot's belief after this report: explained (weight q, existence given the report) or not
        explained = _log_pair(logit + log_e)
        log_not = jnp.log1p(-jnp.minimum(jnp.exp(log_q), 1.0))
        w1 = log_q + explained[:, 1]
        w0 = log_not + pair[:, 1]
        new_logit = jnp.logaddexp(w1, w0) - jnp.logaddexp(log_q + explained[:, 0], log_not + pair[:, 0])
        gain = jnp.sum(cov[:, :, :, None] * s_inv[:, None, :, :], -2)  # [M, 2, 2] cov S^-1
        mean1 = mean + jnp.sum(gain * diff[:, None, :], -1)
        cov1 = cov - jnp.sum(gain[:, :, :, None] * cov[:, None, :, :], -2)
        a = jax.nn.softmax(jnp.stack([w1, w0], -1), axis=-1)  # [M, 2] mixture weights given I = 1
        new_mean = a[:, :1] * mean1 + a[:, 1:] * mean
        d1, d0 = mean1 - new_mean, mean - new_mean
        new_cov = a[:, 0, None, None] * (cov1 + d1[:, :, None] * d1[:, None, :]) + a[:, 1, None, None] * (
            cov + d0[:, :, None] * d0[:, None, :]
        )
        return i + 1, logits.at[l_slot].set(row), new_logit, new_mean, new_cov

    _, logits, _, _, _ = jax.lax.while_loop(
        lambda c: c[0] < count, body, (jnp.asarray(0), logits, state.logit_exists, mean, cov)
    )
    return logits - jax.nn.logsumexp(logits, axis=1, keepdims=True)


class StepSolution(NamedTuple):
    """Result of :func:`solve`: the final ``state``, its ``elbo``, the ``iterations`` (sweeps) run and
    the state's ``posterior``."""

    state: SlotsQState
    elbo: jax.Array
    iterations: jax.Array
    posterior: SlotPosterior


def solve(terms: StepTerms, state: SlotsQState, max_iters: int = 50, tol: float = 1e-6) -> StepSolution:
    """From the start ``state``: Q(c) from :func:`initial_association`, the slot blocks, then sweeps
    until the ELBO changes by less than ``tol * max(1, |ELBO - constant|)`` or ``max_iters`` sweeps
    in all (a ``lax.while_loop``; jit- and vmap-compatible)."""

    def cond(carry):
        i, _, _, value, prev = carry
        scale = jnp.maximum(1.0, jnp.abs(value - terms.constant))
        return (i < max_iters) & ((i < 2) | (jnp.abs(value - prev) > tol * scale))

    def body(carry):
        i, s, post, value, _ = carry
        s, new, post = sweep(terms, s, post)
        return i + 1, s, post, new, value

    state, value, post = block_update(terms, state, initial_association(terms, state))
    start = (jnp.asarray(1), state, post, value, jnp.asarray(-jnp.inf, value.dtype))
    i, state, post, value, _ = jax.lax.while_loop(cond, body, start)
    return StepSolution(state, value, i, post)


@dataclass(frozen=True)
class SlotsGuide:
    """CAVI guide of one step of ``model`` (module docstring), with the CAVI engine's protocol:
    model arguments ``(inputs: StepInputs, prior: SlotPrior)``."""

    model: SceneModel

    def terms(self, inputs: StepInputs, prior: SlotPrior, prev_field: Any = None) -> StepTerms:
        return step_terms(self.model, inputs, prior, prev_field)

    def init(self, rng_key: jax.Array, inputs: StepInputs, prior: SlotPrior, observed: bool = True) -> SlotsQState:
        """The paper's start, then Q(c) from :func:`initial_association` and the slot blocks: the
        state :func:`solve` sweeps from (deterministic; ``rng_key`` unused)."""
        del rng_key, observed
        terms = self.terms(inputs, prior)
        start = initial_state(terms)
        return block_update(terms, start, initial_association(terms, start))[0]

    def sweep(
        self, state: SlotsQState, inputs: StepInputs, prior: SlotPrior, observed: bool = True
    ) -> tuple[SlotsQState, jax.Array]:
        """One sweep and its loss (-ELBO), in one pass (the CAVI engine uses this)."""
        del observed
        state, value, _ = sweep(self.terms(inputs, prior), state)
        return state, -value

    def update(self, state: SlotsQState, inputs: StepInputs, prior: SlotPrior, observed: bool = True) -> SlotsQState:
        return self.sweep(state, inputs, prior)[0]

    def elbo(self, state: SlotsQState, inputs: StepInputs, prior: SlotPrior, observed: bool = True) -> jax.Array:
        del observed
        return elbo(self.terms(inputs, prior), state)

    def check_input(self, inputs: StepInputs, prior: SlotPrior, observed: bool = True) -> None:
        """Sizes (N, L, M) and finiteness, before anything is compiled."""
        del observed
        self.model.check_inputs(inputs)
        m = self.model.num_slots
        d = self.model.pedestrians.dynamics.state_dim
        if prior.logit_exists.shape != (m,) or prior.mean.shape != (m, d) or prior.cov.shape != (m, d, d):
            raise ValueError(
                f"SlotPrior shapes {prior.logit_exists.shape}, {prior.mean.shape}, {prior.cov.shape} "
                f"do not match M={m}, D={d}"
            )
        if not bool(jnp.all(jnp.isfinite(prior.mean)) and jnp.all(jnp.isfinite(prior.cov))):
            raise ValueError("SlotPrior has a non-finite mean or covariance")

    def bind(self, state: SlotsQState):
        """A numpyro guide sampling the model's latent sites from ``state``, under the model's scopes:
        ``{scene}/{slots}/exists_m``, ``component_m``, ``state_m`` (spread < 1) and ``{pda}/assoc``.
        (A probabilistic visibility's ``visible_m`` sites are left to enumeration.)"""
        model = self.model
        slots = model.pedestrians

        def guide(inputs: StepInputs, prior: SlotPrior, observed: bool = True) -> None:
            terms = self.terms(inputs, prior)
            post = posterior(terms, state)
            m = terms.nodes.shape[0]
            with submodel_scope(model.name), submodel_scope(slots.name):
                for j in range(m):
                    i = numpyro.sample(f"exists_{j}", dist.Bernoulli(logits=state.logit_exists[j]))
                    on = jnp.asarray(i, bool)
                    z = numpyro.sample(
                        f"component_{j}", dist.Categorical(logits=jnp.where(on, state.log_q_comp[j], terms.log_w[j]))
                    )
                    if slots.spread < 1.0:
                        loc = jnp.where(on, post.comp_mean[j, z, :2], terms.nodes[j, z, :2])
                        cov = jnp.where(on, post.comp_cov[j, :2, :2], terms.comp_cov[j, :2, :2])
                        numpyro.sample(f"state_{j}", dist.MultivariateNormal(loc, covariance_matrix=cov))
                if m > 1:  # the model has no association site for a single slot
                    with submodel_scope(slots.association.name):
                        with numpyro.plate("observation_slots", terms.obs.shape[0], dim=-1):
                            numpyro.sample("assoc", dist.Categorical(logits=state.log_q_assoc))

        return guide
