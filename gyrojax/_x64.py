"""Turn on float64 before anything else in gyrojax touches JAX."""

import jax

jax.config.update("jax_enable_x64", True)
