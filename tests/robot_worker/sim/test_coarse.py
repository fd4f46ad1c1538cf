"""The coarse twin: laid in the fine cloth's shape layer by layer, and flinging like it."""

from __future__ import annotations

import numpy as np
import pytest

from robot_worker.sim.coarse import TWIN_SPACINGS, CoarseTwin
from robot_worker.sim.garment import BACK, FRONT, LAYER_GAP, garment_set
from robot_worker.sim.rig import SimRig


@pytest.fixture(scope="module")
def template():
    return garment_set("long_sleeve", "train", 1)[0]


def test_the_twin_of_a_flat_shirt_lies_flat_where_its_own_template_puts_it(template) -> None:
    fine = template.mesh()
    twin = CoarseTwin(template, fine, TWIN_SPACINGS[0])
    laid, coarse = twin.state(fine.canonical), twin.rig.mesh
    np.testing.assert_allclose(laid[:, :2], coarse.canonical[:, :2], atol=1e-9)
    # each layer keeps its height (the seams, which lie elsewhere on the coarser grid, within half
    # a gap): taking the nearest fine vertices in 3-D would mix the layers
    assert np.abs(laid[:, 2] - coarse.canonical[:, 2]).max() <= 0.5 * LAYER_GAP + 1e-9
    front, back = coarse.layer == FRONT, coarse.layer == BACK
    assert np.median(laid[front, 2]) - np.median(laid[back, 2]) == pytest.approx(LAYER_GAP, abs=1e-6)


def test_the_twin_follows_a_moved_layer_and_grasps_on_the_layer_it_was_asked(template) -> None:
    fine = template.mesh()
    twin = CoarseTwin(template, fine, TWIN_SPACINGS[0])
    lifted = fine.canonical.copy()
    lifted[fine.layer == FRONT, 2] += 0.1  # the front sheet lifted off the back, seams left down
    laid = twin.state(lifted)
    coarse = twin.rig.mesh
    assert np.allclose(laid[coarse.layer == FRONT, 2], coarse.canonical[coarse.layer == FRONT, 2] + 0.1, atol=0.02)
    assert np.allclose(laid[coarse.layer == BACK, 2], coarse.canonical[coarse.layer == BACK, 2], atol=0.02)
    grasped = coarse.layer[twin.grasp_vertex[fine.layer == FRONT]]
    assert set(np.unique(grasped)) <= {FRONT, 2}  # front or seam, never the back sheet


def test_the_twin_refuses_a_grid_no_coarser_than_the_garment(template) -> None:
    with pytest.raises(ValueError, match="coarser"):
        CoarseTwin(template, template.mesh(), spacing=template.spacing)


@pytest.mark.slow
def test_the_twin_ranks_a_shoulder_fling_over_a_same_sleeve_fling(template) -> None:
    rig = SimRig(template, 0)
    rig.reset("random_lift")
    twin = CoarseTwin(template, rig.mesh, TWIN_SPACINGS[0])
    state = rig.positions.copy()
    kp = rig.mesh.keypoints
    before = twin.metrics(state).coverage
    shoulders = twin.fling(state, state[kp["left_shoulder"]], state[kp["right_shoulder"]])
    one_sleeve = twin.fling(state, state[kp["right_cuff"]], state[kp["right_shoulder"]])
    assert shoulders is not None and one_sleeve is not None
    assert shoulders.coverage > max(before, one_sleeve.coverage) + 0.1
    np.testing.assert_array_equal(rig.positions, state)  # the fine rig is left at its state
