"""Rays into a built scene: what they hit, what misses, and the refusals."""

import numpy as np
import pytest

from inaf_batch.sim import Scene, SceneConfig, preset
from inaf_batch.sim.layout import Label


@pytest.fixture(scope="module")
def street():
    trajectory = preset("straight", 50, seed=1)
    return trajectory, Scene.along(trajectory, SceneConfig(kind="urban", seed=2, traffic=0.0, parked_cars=0.0))


def test_a_ray_down_hits_the_road_mount_height_below(street):
    trajectory, scene = street
    pose = trajectory.poses[25]
    hits = scene.cast(pose[:3, 3][None], (pose[:3, :3] @ [0.0, 0.0, -1.0])[None], trajectory.stamps[25])
    assert hits.distance[0] == pytest.approx(1.73, abs=0.01) and hits.label[0] == Label.ROAD
    assert hits.normal[0] @ (pose[:3, :3] @ [0.0, 0.0, -1.0]) < 0  # facing the ray
    assert 0 < hits.reflectivity[0] <= 1 and not hits.dynamic[0]


def test_a_ray_to_the_sky_misses(street):
    trajectory, scene = street
    pose = trajectory.poses[25]
    hits = scene.cast(pose[:3, 3][None], (pose[:3, :3] @ [0.0, 0.0, 1.0])[None], trajectory.stamps[25])
    assert np.isinf(hits.distance[0]) and hits.label[0] == Label.NONE and not hits.normal[0].any()


def test_a_time_per_ray_gives_the_static_world_the_same_hits(street):
    trajectory, scene = street
    pose = trajectory.poses[25]
    angles = np.linspace(-np.pi, np.pi, 90, endpoint=False)
    directions = np.stack([np.cos(angles), np.sin(angles), np.full_like(angles, -0.1)], -1) @ pose[:3, :3].T
    origins = np.broadcast_to(pose[:3, 3], directions.shape)
    once = scene.cast(origins, directions, trajectory.stamps[25])
    each = scene.cast(origins, directions, np.full(len(angles), trajectory.stamps[25]))
    np.testing.assert_array_equal(once.distance, each.distance)
    np.testing.assert_array_equal(once.label, each.label)


def test_origins_and_directions_must_match(street):
    _, scene = street
    with pytest.raises(ValueError, match="differ"):
        scene.cast(np.zeros((2, 3)), np.zeros((3, 3)), 0.0)
