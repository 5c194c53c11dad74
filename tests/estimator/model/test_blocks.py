"""The transition's block layout (estimator/blocks.py): the blocks put back together are the
transition itself, and a transition without the structure is refused."""

import numpy as np
import pytest

from estimator import MembraneEstimator, choose_measurement_markers, preset
from estimator.model.blocks import kernel_blocks, structure


def _estimator():
    rng = np.random.default_rng(3)
    r, phi = 60 * np.sqrt(rng.uniform(0.01, 0.85, 40)), rng.uniform(-np.pi, np.pi, 40)
    cfg = preset("paper", marker_r_mm=r, marker_phi=phi, measurement=choose_measurement_markers(40, 30, 0))
    return MembraneEstimator(cfg)


def test_the_blocks_reassemble_the_transition():
    est = _estimator()
    ne, nb = est.n_ef, 2 * est.n_ef
    Phi, _ = est.dynamics.discretize(1 / 72)
    Bd, C, D = kernel_blocks(Phi, nb)
    assert Bd.shape == (4, ne) and C.shape == (nb, est.n_z) and D.shape == (est.n_z, est.n_z)
    back = np.zeros_like(Phi)
    i = np.arange(ne)
    back[i, i], back[i, ne + i], back[ne + i, i], back[ne + i, ne + i] = Bd
    back[:nb, nb:], back[nb:, nb:] = C, D
    # entries outside the blocks are round-off (below 1e-12 of the largest): dropped
    np.testing.assert_allclose(back, Phi, rtol=0, atol=1e-12 * np.abs(Phi).max())
    assert np.array_equal(back[back != 0], Phi[back != 0])


def test_block_structure_is_checked():
    est = _estimator()
    Phi, _ = est.dynamics.discretize(1 / 72)
    broken = Phi.copy()
    broken[0, 5] = 0.1                                        # a coupling between two modes
    with pytest.raises(ValueError, match="not block-structured"):
        structure(broken, 2 * est.n_ef)
