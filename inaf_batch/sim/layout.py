"""What a simulated world is made of, before any geometry: the scene kinds and their road
cross-sections (``LAYOUTS``), what to lay along the path (``SceneConfig``), the semantic classes
of surfaces with their SemanticKITTI ids, the materials, and the first hits a cast returns
(``RayHits``). The builders (``scene``) and the ray casting (``ray_cast``) use these."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

SCENE_KINDS = ("urban", "suburban", "corridor", "highway")


class Label(IntEnum):
    """Semantic class of a surface (``RayHits.label``, ``SimScan.label``)."""

    NONE = 0
    ROAD = 1
    LANE_MARKING = 2
    SIDEWALK = 3
    KERB = 4
    TERRAIN = 5
    BUILDING = 6
    WALL = 7
    FENCE = 8
    POLE = 9
    TRUNK = 10
    VEGETATION = 11
    PARKED_CAR = 12
    VEHICLE = 13  # moving
    TUNNEL = 14
    BARRIER = 15
    SIGN = 16


LABELS = tuple(label.name.lower().replace("_", "-") for label in Label)

# SemanticKITTI's class ids (its semantic-kitti.yaml) for each Label: kerbs count as sidewalk;
# tunnel walls, plain walls and barriers as other-structure; a moving vehicle is moving-car.
_SEMANTIC_KITTI_IDS = {
    Label.NONE: 0, Label.ROAD: 40, Label.LANE_MARKING: 60, Label.SIDEWALK: 48, Label.KERB: 48, Label.TERRAIN: 72,
    Label.BUILDING: 50, Label.WALL: 52, Label.FENCE: 51, Label.POLE: 80, Label.TRUNK: 71, Label.VEGETATION: 70,
    Label.PARKED_CAR: 10, Label.VEHICLE: 252, Label.TUNNEL: 52, Label.BARRIER: 52, Label.SIGN: 81,
}
SEMANTIC_KITTI = np.array([_SEMANTIC_KITTI_IDS[label] for label in Label], dtype=np.uint32)  # indexed by a Label's value

# Materials (RayHits.material): how a surface treats the beam beyond its albedo.
OPAQUE = 0
GLASS = 1  # car windows, facade windows: the sensor often gets no return or one from behind
FACADE = 2  # building walls: windows in a regular grid become GLASS at cast time
GROUND_LABELS = (Label.ROAD, Label.LANE_MARKING, Label.SIDEWALK, Label.TERRAIN)


@dataclass(frozen=True)
class RoadLayout:
    """Cross-section of a scene kind (metres; ``u`` positive to the left of the ego lane)."""

    lane_width: float
    lanes: int  # per direction
    parking_right: float
    parking_left: float
    shoulder: float  # outside each carriageway
    median: float
    sidewalk: float
    verge: float  # grass strip beyond the sidewalk (at sidewalk height)
    kerb: float  # kerb height
    centre_line: str  # "dashed", "solid" or "none"
    traffic: float  # default moving vehicles per 100 m of road (all lanes)
    parked_cars: float  # default per 100 m per parking side
    trees: float  # default per 100 m per side
    poles: float  # default lamp posts per 100 m per side
    vehicle_speed: tuple[float, float]  # m/s
    terrain_radius: float

    @property
    def u_right(self) -> float:
        return -0.5 * self.lane_width - self.parking_right - self.shoulder

    @property
    def u_centre(self) -> float:
        return 0.5 * self.lane_width + (self.lanes - 1) * self.lane_width + 0.5 * self.median

    @property
    def u_left(self) -> float:
        return (0.5 * self.lane_width + (2 * self.lanes - 1) * self.lane_width + self.median
                + self.parking_left + self.shoulder)

    @property
    def lanes_left_edge(self) -> float:
        return self.u_left - self.parking_left - self.shoulder

    def lane_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(same-direction lanes other than the ego's, oncoming lanes) centre ``u``."""
        w, n = self.lane_width, self.lanes
        same = w * np.arange(1, n)
        first_oncoming = 0.5 * w + (n - 1) * w + self.median + 0.5 * w
        oncoming = first_oncoming + w * np.arange(n)
        return same, oncoming


LAYOUTS: dict[str, RoadLayout] = {
    "urban": RoadLayout(3.5, 1, 2.1, 2.1, 0.8, 0.0, 3.0, 0.0, 0.13, "dashed",
                        traffic=2.0, parked_cars=4.5, trees=6.0, poles=3.0,
                        vehicle_speed=(7.0, 13.0), terrain_radius=70.0),
    "suburban": RoadLayout(3.0, 1, 2.0, 0.0, 0.0, 0.0, 2.0, 1.5, 0.12, "none",
                           traffic=1.0, parked_cars=3.0, trees=8.0, poles=2.5,
                           vehicle_speed=(7.0, 12.0), terrain_radius=80.0),
    "corridor": RoadLayout(3.5, 1, 0.0, 0.0, 0.5, 0.0, 1.0, 0.0, 0.25, "solid",
                           traffic=1.0, parked_cars=0.0, trees=0.0, poles=0.0,
                           vehicle_speed=(10.0, 15.0), terrain_radius=40.0),
    "highway": RoadLayout(3.6, 3, 0.0, 0.0, 2.5, 3.0, 0.0, 4.0, 0.0, "solid",
                          traffic=2.5, parked_cars=0.0, trees=1.5, poles=1.0,
                          vehicle_speed=(20.0, 30.0), terrain_radius=100.0),
}


@dataclass(frozen=True)
class SceneConfig:
    """What to lay along the trajectory. ``None`` densities take the kind's default (LAYOUTS)."""

    kind: str = "urban"
    seed: int = 0
    traffic: float | None = None  # moving vehicles per 100 m of road, all lanes together
    parked_cars: float | None = None  # per 100 m per side with a parking lane
    trees: float | None = None  # per 100 m per side
    poles: float | None = None  # lamp posts per 100 m per side
    buildings: float = 1.0  # building density factor (0 = none)
    mount_height: float = 1.73  # LiDAR above the road (KITTI); the drive sets it from the sensor
    extension: float = 150.0  # straight road laid beyond both ends of the trajectory, m
    terrain_radius: float | None = None  # heightfield ground within this distance of the path

    def __post_init__(self) -> None:
        if self.kind not in SCENE_KINDS:
            raise ValueError(f"unknown scene kind {self.kind!r}; expected one of {', '.join(SCENE_KINDS)}")
        for name in ("traffic", "parked_cars", "trees", "poles"):
            v = getattr(self, name)
            if v is not None and v < 0:
                raise ValueError(f"SceneConfig.{name} must be >= 0, got {v}")
        if self.mount_height <= 0:
            raise ValueError("mount_height must be > 0")

    @property
    def layout(self) -> RoadLayout:
        return LAYOUTS[self.kind]

    def density(self, name: str) -> float:
        v = getattr(self, name)
        return float(getattr(self.layout, name) if v is None else v)


@dataclass(frozen=True, eq=False)
class RayHits:
    """First hits of M rays. Missing rays: ``distance`` inf, normal 0, label NONE."""

    distance: np.ndarray  # (M,) float32 m along the (unit) direction; inf = no hit
    normal: np.ndarray  # (M, 3) float32 unit, facing the ray origin
    reflectivity: np.ndarray  # (M,) float32 material albedo 0..1
    dynamic: np.ndarray  # (M,) bool: a moving vehicle
    label: np.ndarray  # (M,) uint8 Label
    material: np.ndarray = field(default=None)  # type: ignore[assignment]  # (M,) uint8: OPAQUE or GLASS
