"""The scene kinds' cross-sections, the scene settings and the label tables, without geometry."""

import pytest

from inaf_batch.sim.layout import LABELS, LAYOUTS, SCENE_KINDS, SEMANTIC_KITTI, Label, SceneConfig


def test_every_scene_kind_has_a_layout():
    assert set(LAYOUTS) == set(SCENE_KINDS)


def test_the_road_cross_section_is_measured_from_the_ego_lane():
    urban = LAYOUTS["urban"]
    assert urban.u_right == pytest.approx(-0.5 * 3.5 - 2.1 - 0.8)  # the right parking lane and shoulder
    same, oncoming = LAYOUTS["highway"].lane_centres()  # 3 + 3 lanes of 3.6 m, a 3 m median
    assert same.tolist() == pytest.approx([3.6, 7.2])
    assert oncoming.tolist() == pytest.approx([13.8, 17.4, 21.0])
    assert LAYOUTS["highway"].lanes_left_edge == pytest.approx(21.0 + 1.8)


def test_densities_default_to_the_kind_s_and_can_be_set():
    assert SceneConfig(kind="suburban").density("trees") == LAYOUTS["suburban"].trees
    assert SceneConfig(kind="suburban", trees=0.0).density("trees") == 0.0
    with pytest.raises(ValueError, match="unknown scene kind"):
        SceneConfig(kind="moon")
    with pytest.raises(ValueError, match="traffic"):
        SceneConfig(traffic=-1.0)


def test_labels_map_to_semantic_kitti_classes():
    assert len(SEMANTIC_KITTI) == len(Label) == len(LABELS)
    assert SEMANTIC_KITTI[Label.ROAD] == 40 and SEMANTIC_KITTI[Label.VEHICLE] == 252 and SEMANTIC_KITTI[Label.PARKED_CAR] == 10
    assert SEMANTIC_KITTI[Label.KERB] == SEMANTIC_KITTI[Label.SIDEWALK] == 48
    assert LABELS[Label.LANE_MARKING] == "lane-marking"
