"""Session 18: bippo_jax.normalization against Brax's running_statistics on the same batches
(20 batches [8, 10, 64, 11] of shifting scale and mean): mean, std and normalized values.

    python normalizer_vs_brax.py
"""

import jax
import jax.numpy as jnp
from brax.training.acme import running_statistics as rs

from bippo_jax import normalization as N

key = jax.random.PRNGKey(1)
b = rs.init_state(jnp.zeros((11,)))
o = N.init_stats(11)
for i in range(20):
    key, k = jax.random.split(key)
    x = jax.random.normal(k, (8, 10, 64, 11)) * jnp.linspace(0.05, 3, 11) * (1 + 0.1 * i) + i * 0.2
    b = rs.update(b, x)
    o = N.update_stats(o, x, jnp.ones(x.shape, bool))
    z_b, z_o = rs.normalize(x, b), N.normalize(o, x)
print(
    "max |mean diff|",
    float(jnp.abs(b.mean - o.mean).max()),
    "max |std rel diff|",
    float(jnp.abs(b.std / N.std(o) - 1).max()),
    "max |z diff|",
    float(jnp.abs(z_b - z_o).max()),
)
