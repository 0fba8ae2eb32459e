"""The suite runs with jaxtyping's runtime shape checks on (`--jaxtyping-packages` in
pyproject.toml's pytest options): an annotated function given or returning the wrong shape
fails inside the suite, as diffrax's tests do."""

import jax.numpy as jnp
import pytest
from jaxtyping import TypeCheckError

from gyrojax.params import DriveMode


def test_wrong_shapes_fail_in_the_suite():
    # `DriveMode`'s leaves are annotated as scalars (`Float[Array, ""]`).
    DriveMode(3436.88, 8129.82, 2e-6, 1e10)
    with pytest.raises(TypeCheckError):
        DriveMode(jnp.zeros(3), 8129.82, 2e-6, 1e10)
