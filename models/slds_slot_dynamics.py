"""A fitted rSLDS as the hidden pedestrians' slot dynamics (the :class:`~navsds.models.association.Dynamics`
protocol), by moment matching its modes' predictions.

The rSLDS works on the kinematic state ``s = (x, y, vx, vy)`` (metres, m/s) divided by a per-dimension
``scale``, in an agent's egocentric frame (as :func:`~navsds.inference.slds_fit.fit_kinematic_slds`
fits it). One step of :meth:`SLDSSlotDynamics.predict`: the belief ``N(s)`` is mapped to the model's
frame and units; the next mode's probabilities (the transitions part's ``mode_probabilities``: the
previous mode drawn from the stationary distribution of the chain frozen at the state) are integrated
over the belief by a 2-D Gauss-Hermite rule on the directions the logits vary along; each node and
mode predicts an affine Gaussian; the mixture is moment-matched to one Gaussian and mapped back.
The approximations (the forgotten mode, the softmax's expectation, one Gaussian) and the frame's
meaning are in :doc:`/models/slds`. The fit's time step must be the scene's
(:class:`~navsds.models.slds_params.SLDSParams` carries none, so nothing can check it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist

from navsds.models.association import ConstantVelocity
from navsds.models.slds_params import SLDSParams
from navsds.models.slds_transitions import RecurrentTransitions, SLDSTransitions
from navsds.numerics.quadrature import gauss_hermite

STATE_DIM = 4
#: Floor of the quadrature directions' variances, in units of the largest one times the dtype's
#: epsilon: a direction the belief does not spread along (a point mass, a rank-deficient logit map)
#: gets its nodes at the mean instead of 0 / 0, and the rounding of a near-zero variance (about eps
#: times the largest) cannot blow its gain up.
_FLOOR_EPS = 16.0


# --------------------------------------------------------------------------------------------------
# Pure functions (scaled model units)


def logit_directions(weights: jax.Array, cov: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The two directions of ``u`` the transition logits vary most along under ``cov``.

    Args:
        weights: [K, D] the recurrence weights R (softmax is shift invariant: they are centred).
        cov: [..., D, D] the belief's covariance.

    Returns:
        directions [..., 2, D] (rows ``v_i^T R_c``, ``v_i`` the top two eigenvectors of the logits'
        covariance ``R_c cov R_c^T``) and their variances [..., 2] (``directions cov directions^T``
        is diagonal with them; 0 for a direction the logits do not vary along).
    """
    centred = weights - jnp.mean(weights, axis=0, keepdims=True)
    pad = max(0, 2 - centred.shape[0])  # one mode: no logit varies, any two (null) directions do
    centred = jnp.concatenate([centred, jnp.zeros((pad, centred.shape[1]), centred.dtype)])
    logit_cov = centred @ cov @ centred.T
    variances, vectors = jnp.linalg.eigh(0.5 * (logit_cov + jnp.swapaxes(logit_cov, -1, -2)))
    top = vectors[..., -2:]  # eigh sorts ascending
    return jnp.swapaxes(top, -1, -2) @ centred, jnp.maximum(variances[..., -2:], 0.0)


def quadrature_nodes(
    mean: jax.Array, cov: jax.Array, directions: jax.Array, variances: jax.Array, points_per_axis: int
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``N(mean [..., D], cov [..., D, D])`` as a Gaussian sum split along ``directions`` [..., 2, D]
    (variances [..., 2] under ``cov``): node j is ``mean + gain xi_j`` with ``gain = cov directions^T
    diag(variances)^-1/2`` and ``xi_j`` the 2-D Gauss-Hermite nodes; every node keeps the residual
    covariance ``cov - gain gain^T``, so the sum has exactly ``mean`` and ``cov`` (n >= 2 nodes per axis).

    Returns:
        nodes [..., J, D], log weights [J] (normalised), residual covariance [..., D, D], J = n^2.
    """
    xi, log_w = gauss_hermite(points_per_axis)
    xi = jnp.asarray(xi, mean.dtype)
    info = jnp.finfo(mean.dtype)
    floor = _FLOOR_EPS * info.eps * jnp.max(variances, axis=-1, keepdims=True) + info.tiny
    gain = (cov @ jnp.swapaxes(directions, -1, -2)) * jax.lax.rsqrt(variances + floor)[..., None, :]  # [..., D, 2]
    nodes = mean[..., None, :] + jnp.einsum("...di,ji->...jd", gain, xi)
    resid = cov - gain @ jnp.swapaxes(gain, -1, -2)
    return nodes, jnp.asarray(log_w, mean.dtype), 0.5 * (resid + jnp.swapaxes(resid, -1, -2))


def predict_scaled(
    params: SLDSParams, transitions: SLDSTransitions, mean: jax.Array, cov: jax.Array, points_per_axis: int
) -> tuple[jax.Array, jax.Array]:
    """One step of the rSLDS from ``N(mean [..., D], cov [..., D, D])`` in scaled model units,
    moment-matched to one Gaussian (module docstring, steps 2-3): (mean [..., D], cov [..., D, D])."""
    directions, variances = logit_directions(params.R, cov)
    nodes, log_w, resid = quadrature_nodes(mean, cov, directions, variances, points_per_axis)
    weights = jnp.exp(log_w)[:, None] * transitions.mode_probabilities(params, nodes)  # [..., J, K]
    means = jnp.einsum("kde,...je->...jkd", params.A, nodes) + params.b  # [..., J, K, D]
    covs = params.A @ resid[..., None, :, :] @ jnp.swapaxes(params.A, -1, -2) + params.Q  # [..., K, D, D]
    out_mean = jnp.einsum("...jk,...jkd->...d", weights, means)
    centred = means - out_mean[..., None, None, :]
    out_cov = jnp.einsum("...k,...kde->...de", jnp.sum(weights, axis=-2), covs) + jnp.einsum(
        "...jk,...jkd,...jke->...de", weights, centred, centred
    )
    return out_mean, 0.5 * (out_cov + jnp.swapaxes(out_cov, -1, -2))


def _block_rotation(heading: float) -> np.ndarray:
    """[4, 4] rotation by ``heading`` of position and velocity alike."""
    c, s = np.cos(heading), np.sin(heading)
    rot = np.array([[c, -s], [s, c]])
    return np.kron(np.eye(2), rot)


# --------------------------------------------------------------------------------------------------
# The Dynamics


@dataclass(frozen=True, eq=False)
class SLDSSlotDynamics:
    """A fitted rSLDS over ``(x, y, vx, vy)`` as slot dynamics (module docstring; the frame and the
    approximations: :doc:`/models/slds`).

    Attributes:
        params: the rSLDS's point parameters in scaled model units (D = 4; K modes). Read: A, b, Q
            [K, 4, 4] / [K, 4] / [K, 4, 4], trans_logits [K, K], R [K, 4], r [K]; the initial-state
            and emission fields are carried but unused. Held as read-only float64 numpy arrays.
        scale: [4] the per-dimension scale the fit divided the state by (metres, metres, m/s, m/s).
        transitions: the fit's transitions part (its ``mode_probabilities`` weigh the modes).
        velocity_std: m/s, prior spread of an unseen pedestrian's velocity in :meth:`initial` (mean 0).
        origin: [2] metres, the world point that is the model frame's origin.
        heading: radians, the world direction of the model frame's +x axis.
        points_per_axis: Gauss-Hermite nodes per axis of the quadrature over the logits' directions
            (n^2 nodes; n >= 2, so that the nodes keep the belief's covariance).

    Compared and hashed by value (the arrays' bytes), so that a model holding it can key a compile cache.
    """

    params: SLDSParams
    scale: Sequence[float]
    transitions: SLDSTransitions = field(default_factory=RecurrentTransitions)
    velocity_std: float = 1.0
    origin: Sequence[float] = (0.0, 0.0)
    heading: float = 0.0
    points_per_axis: int = 5
    state_dim: int = field(default=STATE_DIM, init=False)

    def __post_init__(self) -> None:
        if not isinstance(self.transitions, SLDSTransitions):
            raise ValueError(
                f"SLDSSlotDynamics.transitions must be a transitions part (RecurrentTransitions, ...), "
                f"got {self.transitions!r}"
            )
        object.__setattr__(self, "params", _checked_params(self.params, self.transitions))
        scale = np.asarray(self.scale, dtype=np.float64)
        if scale.shape != (STATE_DIM,):
            raise ValueError(f"SLDSSlotDynamics.scale must have shape ({STATE_DIM},), got {scale.shape}")
        if not (np.all(np.isfinite(scale)) and np.all(scale > 0)):
            raise ValueError(f"SLDSSlotDynamics.scale must be positive and finite, got {scale}")
        origin = np.asarray(self.origin, dtype=np.float64)
        if origin.shape != (2,) or not np.all(np.isfinite(origin)):
            raise ValueError(f"SLDSSlotDynamics.origin must be 2 finite numbers (metres), got {self.origin}")
        if not np.isfinite(self.heading):
            raise ValueError(f"SLDSSlotDynamics.heading must be finite, got {self.heading}")
        if not self.velocity_std > 0:
            raise ValueError(f"SLDSSlotDynamics.velocity_std must be positive, got {self.velocity_std}")
        if int(self.points_per_axis) != self.points_per_axis or self.points_per_axis < 2:
            raise ValueError(
                f"SLDSSlotDynamics.points_per_axis must be an integer >= 2, got {self.points_per_axis}"
            )
        object.__setattr__(self, "scale", tuple(float(v) for v in scale))
        object.__setattr__(self, "origin", tuple(float(v) for v in origin))
        object.__setattr__(self, "heading", float(self.heading))
        object.__setattr__(self, "velocity_std", float(self.velocity_std))
        object.__setattr__(self, "points_per_axis", int(self.points_per_axis))

    @classmethod
    def from_fitted(
        cls,
        fitted: Any,
        *,
        velocity_std: float = 1.0,
        origin: Sequence[float] = (0.0, 0.0),
        heading: float = 0.0,
        points_per_axis: int = 5,
    ) -> SLDSSlotDynamics:
        """From a fit of the kinematic state: anything with ``model`` (the
        :class:`~navsds.models.slds.SLDS`), ``params`` and ``scale`` [4], such as
        :class:`~navsds.inference.slds_fit.SLDSFitted`. A latent-state fit is rewritten on the
        kinematic state by its emissions part (``in_observation_frame``: identity emissions only).

        Raises:
            ValueError: the fit's state is not 4-D, its transitions take inputs, or its latent state
                is not the observation.
        """
        model = fitted.model
        if model.latent_dim != STATE_DIM:
            raise ValueError(f"fitted: the rSLDS state has {model.latent_dim} dims, the kinematic state {STATE_DIM}")
        if fitted.params.W is not None:
            raise ValueError("fitted: input-driven transitions; the slots have no inputs to drive them")
        params = jax.tree_util.tree_map(lambda v: np.asarray(v, dtype=np.float64), fitted.params)
        if model.emissions is not None:
            try:
                params = model.emissions.in_observation_frame(params)
            except ValueError as err:
                raise ValueError(f"fitted: {err}") from None
        return cls(
            params,
            fitted.scale,
            model.transitions,
            velocity_std=velocity_std,
            origin=origin,
            heading=heading,
            points_per_axis=points_per_axis,
        )

    # --- the frame ---------------------------------------------------------------------------------

    def _frame(self, dtype) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(W [4, 4], W^-1 [4, 4], shift [4]): ``u = W (s - shift)``, ``s = shift + W^-1 u``."""
        rot = _block_rotation(self.heading)
        scale = np.asarray(self.scale)
        to_model = rot.T / scale[:, None]  # diag(scale)^-1 Rot^T
        to_world = rot * scale[None, :]  # Rot diag(scale)
        shift = np.concatenate([np.asarray(self.origin), np.zeros(2)])
        return tuple(jnp.asarray(a, dtype) for a in (to_model, to_world, shift))

    def _params(self, dtype) -> SLDSParams:
        return jax.tree_util.tree_map(lambda v: jnp.asarray(v, dtype), self.params)

    # --- the Dynamics protocol -------------------------------------------------------------------

    def initial(self, mean: jax.Array, cov: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``mean`` [..., 2], ``cov`` [..., 2, 2] -> [..., 4], [..., 4, 4]: velocity 0 +- velocity_std,
        independent of the position (the lift of :meth:`~navsds.models.association.ConstantVelocity.initial`)."""
        return ConstantVelocity(velocity_std=self.velocity_std).initial(mean, cov)

    def predict(self, mean: jax.Array, cov: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The moment-matched one-step prediction (module docstring) of ``N(mean [..., 4], cov [..., 4, 4])``
        (world frame; metres, m/s): (mean [..., 4], cov [..., 4, 4]). Batched over the leading dims."""
        _check_state(mean, cov)
        dtype = jnp.result_type(mean, cov, float)
        to_model, to_world, shift = self._frame(dtype)
        u = (mean - shift) @ to_model.T
        p = to_model @ cov @ to_model.T
        u_next, p_next = predict_scaled(self._params(dtype), self.transitions, u, p, self.points_per_axis)
        cov_next = to_world @ p_next @ to_world.T
        return shift + u_next @ to_world.T, 0.5 * (cov_next + jnp.swapaxes(cov_next, -1, -2))

    def transition(self, state: jax.Array) -> dist.Distribution:
        """The step's distribution from ``state`` [..., 4] (world frame): a mixture over the K modes
        (batch shape [...], event [4]) with the weights :meth:`predict` uses at a point mass."""
        _check_state(state)
        dtype = jnp.result_type(state, float)
        to_model, to_world, shift = self._frame(dtype)
        par = self._params(dtype)
        u = (state - shift) @ to_model.T
        probs = self.transitions.mode_probabilities(par, u)  # [..., K]
        loc = shift + (jnp.einsum("kde,...e->...kd", par.A, u) + par.b) @ to_world.T  # [..., K, 4]
        cov = to_world @ par.Q @ to_world.T  # [K, 4, 4]
        comps = dist.MultivariateNormal(loc, covariance_matrix=0.5 * (cov + jnp.swapaxes(cov, -1, -2)))
        return dist.MixtureSameFamily(dist.Categorical(probs=probs), comps)

    # --- value semantics (arrays are not hashable) -----------------------------------------------

    def _key(self) -> tuple:
        arrays = tuple((a.shape, a.tobytes()) for a in jax.tree_util.tree_leaves(self.params))
        return (
            arrays, self.scale, self.transitions, self.velocity_std, self.origin, self.heading, self.points_per_axis
        )

    def __eq__(self, other: object) -> bool:
        return isinstance(other, SLDSSlotDynamics) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())


def _check_state(mean: jax.Array, cov: jax.Array | None = None) -> None:
    """Shapes only (static under jit): ``mean`` [..., 4], ``cov`` [..., 4, 4]."""
    if mean.shape[-1:] != (STATE_DIM,):
        raise ValueError(f"SLDSSlotDynamics: the state must be [..., {STATE_DIM}], got shape {mean.shape}")
    if cov is not None and cov.shape[-2:] != (STATE_DIM, STATE_DIM):
        raise ValueError(f"SLDSSlotDynamics: the covariance must be [..., 4, 4], got shape {cov.shape}")


def _checked_params(params: SLDSParams, transitions: SLDSTransitions) -> SLDSParams:
    """``params`` as read-only float64 numpy arrays, with clear errors naming the field for wrong
    shapes, non-finite values, a covariance Q_k that is not positive definite, and transition logits
    the transitions part cannot weigh modes with (``check_mode_logits``)."""
    if not isinstance(params, SLDSParams):
        raise ValueError(f"SLDSSlotDynamics.params must be SLDSParams, got {type(params).__name__}")
    if params.W is not None:
        raise ValueError("SLDSSlotDynamics.params.W: input-driven transitions; the slots have no inputs to drive them")
    arrays = {}
    for name, value in zip(params._fields, params, strict=True):
        if value is None:
            continue
        arr = np.array(value, dtype=np.float64)
        arr.flags.writeable = False
        arrays[name] = arr
    k = arrays["A"].shape[0] if arrays["A"].ndim == 3 else -1
    d = STATE_DIM
    shapes = {"A": (k, d, d), "b": (k, d), "Q": (k, d, d), "trans_logits": (k, k), "R": (k, d), "r": (k,)}
    for name, shape in shapes.items():
        if arrays[name].shape != shape or k < 1:
            raise ValueError(
                f"SLDSSlotDynamics.params.{name} must have shape {shape} (K modes, D = {d}: the kinematic state "
                f"x, y, vx, vy), got {arrays[name].shape}"
            )
    for name in shapes:
        if name == "trans_logits":
            transitions.check_mode_logits(arrays[name], "SLDSSlotDynamics.params.trans_logits")
        elif not np.all(np.isfinite(arrays[name])):
            raise ValueError(f"SLDSSlotDynamics.params.{name} has a non-finite value")
    for j, q in enumerate(arrays["Q"]):
        if not np.allclose(q, q.T, rtol=1e-9, atol=1e-12) or np.any(np.linalg.eigvalsh(q) <= 0):
            raise ValueError(f"SLDSSlotDynamics.params.Q[{j}] is not a symmetric positive-definite covariance")
    return SLDSParams(**arrays)
