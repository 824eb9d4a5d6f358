"""BI-PPO's imputer: a Gaussian belief over s_t filtered through a learned transition model.

Per step (paper Eqs. b̃_t, b_t and Algorithm 1), in normalized coordinates:

    b̃_t = N(f^μ(μ_{t−1}, a_{t−1}), f^Σ(μ_{t−1}, a_{t−1}))   (b̃_1, learned, at an episode start)
    b_t  = kalman_update(b̃_t, x_t, w_t, Σε)
    π(b_t) = π(μ_t, Σ_t)

(``predict_covariance="model"``, the paper: the belief's own Σ_{t−1} is not carried
forward; ``"linearized"`` adds it through the Jacobian of the mean, as an extended Kalman
filter does: Σ̃_t = J Σ_{t−1} Jᵀ + f^Σ, J = ∂f^μ/∂μ at μ_{t−1}, so that a run of missing
steps widens the belief instead of leaving it at the one-step noise), and its loss term is
the model's local approximation (paper L̂^model_ψ'):

    −log N(H x_t | H f^μ(μ'_{t−1}, a_{t−1}), H (f^Σ(μ'_{t−1}, a_{t−1}) + Σε) Hᵀ),

with μ'_{t−1} the previous belief under a stop-gradient (the parameters ψ' of the filter
pass are held fixed); at an episode start the term scores x_1 under b̃_1 + Σε. The belief
handed to the policy is also stop-gradiented: the model is trained by its likelihood only,
and the shared first layer by all three terms.

The update re-filters each stored sequence with the current model (Algorithm 1, line 14)
from the belief stored at the sequence's start, because the trainer re-runs ``step``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from bippo_jax import normalization
from bippo_jax.belief import (
    Belief,
    filter_step,
    finite_or,
    log_likelihood_in_form,
    precise_matmul,
    predict_prior,
    symmetrize,
)
from bippo_jax.methods.base import Imputation, StepInput
from bippo_jax.networks import InitialBelief, Torso, TransitionHead


def belief_feature_dim(kind: str, obs_dim: int) -> int:
    return {"mean": 0, "diag": obs_dim, "cholesky": obs_dim * (obs_dim + 1) // 2}[kind]


def uncertainty_features(kind: str, cov: jax.Array) -> jax.Array:
    """How Σ_t enters the policy: nothing, √diag Σ, or the entries of chol(Σ)."""
    if kind == "mean":
        return jnp.zeros((0,), cov.dtype)
    if kind == "diag":
        return jnp.sqrt(jnp.maximum(jnp.diagonal(cov), 0.0))
    if kind == "cholesky":
        dim = cov.shape[-1]
        jitter = 1e-6 * jnp.eye(dim, dtype=cov.dtype)
        rows, cols = np.tril_indices(dim)
        return jnp.linalg.cholesky(cov + jitter)[rows, cols]
    raise ValueError(f"unknown belief_features {kind!r}; allowed: mean, diag, cholesky")


def scored(log_lik: jax.Array) -> jax.Array:
    """A step's log-likelihood for the model loss: 0 where float32 could not compute it (its
    update failed, ``belief.finite_or``), so one such step does not make the loss NaN."""
    return jnp.where(jnp.isfinite(log_lik), log_lik, 0.0)


@dataclasses.dataclass(frozen=True)
class BeliefImputer:
    hidden: int = 64
    min_std: float = 1e-3
    noise_floor: float = 0.0  # Σε = diag(max(σᵢ², floor²)); see ``noise_cov``
    min_variance: float = 1e-6  # f^Σ = GGᵀ + min_variance·I; see ``transition_cov``
    belief_features: str = "diag"
    share_first_layer: bool = True
    predict_covariance: str = "model"  # "model" (the paper) or "linearized" (EKF), see the module doc
    kalman_update: str = "whitened"  # belief.KALMAN_FORMS (see Config's doc)
    name: str = "bi"
    observes_clean: bool = False
    trains_through_state: bool = False  # its belief enters each step under a stop-gradient

    def _modules(self, obs_dim: int):
        return (
            TransitionHead(obs_dim=obs_dim, hidden=self.hidden, min_std=self.min_std),
            InitialBelief(obs_dim=obs_dim),
            Torso(self.hidden),
        )

    def init(self, key, obs_dim, action_dim):
        transition, initial, torso = self._modules(obs_dim)
        k_transition, k_initial, k_torso = jax.random.split(key, 3)
        feature = jnp.zeros((self.hidden,))
        params = {
            "transition": transition.init(k_transition, feature, jnp.zeros((obs_dim,)), jnp.zeros((action_dim,))),
            "initial": initial.init(k_initial),
        }
        if not self.share_first_layer:
            params["torso"] = torso.init(k_torso, jnp.zeros((obs_dim,)))
        return params

    def initial_state(self, params, obs_dim, action_dim):
        return Belief(mean=jnp.zeros((obs_dim,)), cov=jnp.eye(obs_dim))

    def predict_fn(self, params, obs_dim, first_layer):
        """(b_{t−1}, a_{t−1}) ↦ b̃_t, and the learned initial belief b̃_1."""
        transition, initial_module, torso = self._modules(obs_dim)
        if not self.share_first_layer:
            first_layer = lambda s: torso.apply(params["torso"], s)  # noqa: E731

        @jax.named_scope("transition")
        def predict(belief, action):
            def transition_fn(mean):
                next_mean, chol = transition.apply(params["transition"], first_layer(mean), mean, action)
                return next_mean, (next_mean, chol)

            if self.predict_covariance == "model":
                # The paper: b̃_{t+1} = T(· | E[s_t], a_t); Σ_t is not propagated.
                _, (next_mean, chol) = transition_fn(belief.mean)
                return Belief(next_mean, self.transition_cov(chol))
            # An extended Kalman filter's predict: Σ̃ = J Σ Jᵀ + f^Σ, J = ∂f^μ/∂μ at μ_t.
            jacobian, (next_mean, chol) = jax.jacfwd(transition_fn, has_aux=True)(belief.mean)
            propagated = precise_matmul(precise_matmul(jacobian, belief.cov), jacobian.T)
            return Belief(next_mean, symmetrize(propagated + self.transition_cov(chol)))

        init_mean, init_chol = initial_module.apply(params["initial"])
        return predict, Belief(init_mean, precise_matmul(init_chol, init_chol.T))

    def _imputation(self, posterior: Belief, log_lik, fallback=None) -> Imputation:
        shown = jax.lax.stop_gradient(posterior)
        return Imputation(
            state=shown.mean,
            extra=uncertainty_features(self.belief_features, shown.cov),
            imputed=shown.mean,
            loss=-log_lik,
            fallback=fallback,
        )

    def transition_cov(self, chol: jax.Array) -> jax.Array:
        """f^Σ = G Gᵀ (+ min_variance · I). G's diagonal floor ``min_std`` bounds no eigenvalue of
        G Gᵀ: with exact observations the model learned directions of variance ~10⁻⁸ beside ones
        of ~10, which the update's jitter then hides (experiments/results/paper_layout_grid_idp/)."""
        if self.min_variance > 0:  # a static choice: without it, the same program as before
            # [G, √v·I][G, √v·I]ᵀ = GGᵀ + v·I as one product: an add after the product is fused
            # into it by XLA in some programs and not in others, which broke bit-exact resume.
            floor = jnp.sqrt(jnp.asarray(self.min_variance, chol.dtype)) * jnp.eye(chol.shape[-1], dtype=chol.dtype)
            chol = jnp.concatenate([chol, floor], axis=-1)
        return precise_matmul(chol, chol.T)

    def noise_cov(self, noise_var: jax.Array) -> jax.Array:
        """Σε the filter assumes: diag(max(σᵢ², floor²)). With exact observations (σ = 0) and no
        floor the model's likelihood is unbounded, and on InvertedDoublePendulum its Σ̃ reached
        condition numbers float32 cannot factor (experiments/results/paper_layout_grid_idp/)."""
        return jnp.diag(jnp.maximum(noise_var, self.noise_floor**2))

    def step(self, params, state: Belief, inp: StepInput, noise_var, first_layer):
        predict, initial = self.predict_fn(params, inp.obs.shape[-1], first_layer)
        # A non-finite belief never reaches the policy or the next step (belief.finite_or):
        # a carried one restarts the filter as at an episode start, a failed update keeps
        # b̃_t (or b̃_1), and that step's likelihood leaves the loss (if its NaN still reaches
        # the gradient, update.finite_step skips the step). ``fallback`` counts both.
        carried, restarted = finite_or(jax.lax.stop_gradient(state), initial)
        posterior, prior, log_lik = filter_step(
            predict,
            initial,
            carried,
            inp.obs,
            inp.mask,
            inp.prev_action,
            inp.is_first | (restarted > 0),
            self.noise_cov(noise_var),
            self.kalman_update,
        )
        posterior, failed = finite_or(posterior, finite_or(prior, initial)[0])
        return posterior, self._imputation(posterior, scored(log_lik), jnp.maximum(restarted, failed))

    def replay_step(self, params, state: Belief, posterior: Belief, inp: StepInput, noise_var, first_layer):
        """``step``'s imputation when its posterior b_t is already known, computed with the
        same parameter values (``Agent.replay``'s forward pass). The policy sees b_t under a
        stop-gradient, so only the loss needs b̃_t, with gradients:
        −log N(H x_t | H μ̃_t, H (Σ̃_t + Σε) Hᵀ): one Cholesky factor and one triangular solve
        of a vector, without the gain's D right-hand sides or the Joseph form's products.
        """
        predict, initial = self.predict_fn(params, inp.obs.shape[-1], first_layer)
        carried, restarted = finite_or(jax.lax.stop_gradient(state), initial)  # as ``step``
        prior = predict_prior(predict, initial, carried, inp.prev_action, inp.is_first | (restarted > 0))
        log_lik = log_likelihood_in_form(
            self.kalman_update, inp.obs, inp.mask, prior.mean, prior.cov, self.noise_cov(noise_var)
        )
        return self._imputation(posterior, scored(log_lik), jnp.zeros((), posterior.mean.dtype))

    def renormalize(self, state: Belief, old, new):
        """z' = (m_old + s_old z − m_new) / s_new and Σ' = r Σ rᵀ with r = s_old / s_new."""
        ratio = normalization.std(old) / normalization.std(new)
        mean = normalization.renormalize(state.mean, old, new)
        return Belief(mean=mean, cov=state.cov * ratio[:, None] * ratio[None, :])


def from_config(config) -> BeliefImputer:
    return BeliefImputer(
        hidden=config.model_hidden,
        min_std=config.min_std,
        noise_floor=config.noise_floor,
        min_variance=config.min_variance,
        belief_features=config.belief_features,
        share_first_layer=config.share_first_layer,
        predict_covariance=config.predict_covariance,
        kalman_update=config.kalman_update,
    )
