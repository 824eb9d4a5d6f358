"""bippo_jax: Belief-Imputation PPO for incomplete and noisy observations, on Brax/MJX.

Entry points: ``bippo_jax.config.make_config``, ``bippo_jax.train.make_train`` and the
command line ``python -m bippo_jax.train``. The belief filter's public functions are
``bippo_jax.belief.kalman_update`` and ``bippo_jax.belief.masked_log_likelihood``.
"""

__version__ = "0.1.0"
