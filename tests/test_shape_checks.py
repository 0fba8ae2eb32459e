"""jaxtyping's runtime checks are on in the suite (pyproject addopts): wrong shapes raise."""

import jax.numpy as jnp
import numpy as np
import pytest
from jaxtyping import TypeCheckError

from fitting.whitening import RowNoiseWhitener
from gyrojax.params import DriveMode


def test_a_wrong_shape_in_gyrojax_raises():
    DriveMode(3436.88, 3000.0, 1e-6, 1e10)  # scalars, as annotated
    with pytest.raises(TypeCheckError, match="Float"):
        DriveMode(jnp.full(3, 3436.88), 3000.0, 1e-6, 1e10)  # f_hz: Float[Array, ""]


def test_a_wrong_shape_in_fitting_raises():
    # A two-state whitener of three rows; `whiten` takes rows first: Float[Array, "rows ..."].
    whitener = RowNoiseWhitener(0.5 * np.eye(2), np.ones(2), np.zeros((3, 2)), np.ones(3))
    assert whitener.whiten(jnp.ones((3, 2))).shape == (3, 2)
    with pytest.raises(TypeCheckError, match="rows"):
        whitener.whiten(jnp.float64(1.0))  # no row axis
