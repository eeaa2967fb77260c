"""The TF tree of a log, with tf2's semantics, on numpy arrays.

- Edges: each frame has at most one parent. A static edge (``/tf_static``) holds one transform,
  valid at every time (the last one logged wins, as tf2's static cache keeps the latest). A
  dynamic edge (``/tf``) holds stamped samples, interpolated as ground-truth tracks are
  (``PoseTrack.interpolate``: linear + SLERP, no extrapolation outside its samples).
- Chains: ``lookup(target, source, stamps)`` is the pose of ``source`` in ``target``
  (``T_target_source``): both frames are walked up to their common ancestor, the source's edges
  composed going up and the target's inverted coming down, so a chain may cross the tree.
- A frame given two parent transforms (two parents, or one on two topics, or on /tf and /tf_static)
  is ambiguous: an error when a chain walks through it, ignored otherwise, so one odd corner of
  a large tree does not block the chains that never touch it.
- Edges are built from their samples only when a chain first walks them: a bad sample (zero
  quaternion) on an unused edge is no error."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from inaf_batch.geometry.dual_quaternion import quaternion_from_matrix
from inaf_batch.geometry.se3 import inverse
from inaf_batch.sources.ground_truth import PoseError, PoseTrack, Sample


class TfError(ValueError):
    """A chain that cannot be looked up; the source adds the file."""


class NotConnected(TfError):
    """The two frames lie in different trees (or one is in none)."""

    def __init__(self, target: str, source: str, roots: tuple[str, str]) -> None:
        super().__init__(f"no TF chain connects '{target}' and '{source}' (their roots: '{roots[0]}', '{roots[1]}')")
        self.target, self.source, self.roots = target, source, roots


@dataclass(frozen=True)
class Edge:
    """The pose of ``child`` in ``parent`` from one topic: a one-sample track when static."""

    parent: str
    child: str
    topic: str
    static: bool
    track: PoseTrack

    def poses_at(self, stamps_ns: np.ndarray) -> np.ndarray:
        """(N, 4, 4) parent <- child at ``stamps_ns`` (covered by the track when dynamic)."""
        if self.static:
            return np.broadcast_to(self.track.interpolate(self.track.stamps_ns[:1])[0], (len(stamps_ns), 4, 4))
        return self.track.interpolate(stamps_ns)


@dataclass(frozen=True)
class TfChain:
    """``target`` <- ``source``: ``up`` the source's edges to the common ancestor, ``down`` the
    target's (both listed from the frame upwards)."""

    target: str
    source: str
    up: tuple[Edge, ...] = ()
    down: tuple[Edge, ...] = ()

    @classmethod
    def identity(cls, frame: str) -> "TfChain":
        return cls(frame, frame)

    @property
    def edges(self) -> tuple[Edge, ...]:
        return self.up + self.down

    @property
    def dynamic_edges(self) -> tuple[Edge, ...]:
        return tuple(e for e in self.edges if not e.static)

    def covers(self, stamps_ns: np.ndarray) -> np.ndarray:
        """Which stamps every dynamic edge of the chain covers (interpolation, no extrapolation)."""
        inside = np.ones(len(stamps_ns), dtype=bool)
        for edge in self.dynamic_edges:
            inside &= edge.track.covers(stamps_ns)
        return inside

    def poses_at(self, stamps_ns: np.ndarray) -> np.ndarray:
        """(N, 4, 4) poses of ``source`` in ``target`` at ``stamps_ns``."""
        stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
        if not self.covers(stamps_ns).all():
            raise TfError(f"a stamp outside the /tf samples of the chain '{self.target}' -> '{self.source}'")
        ancestor_source = _compose_upwards(self.up, stamps_ns)
        ancestor_target = _compose_upwards(self.down, stamps_ns)
        return inverse(ancestor_target) @ ancestor_source


def _compose_upwards(edges: tuple[Edge, ...], stamps_ns: np.ndarray) -> np.ndarray:
    """ancestor <- frame along ``edges`` (listed from the frame up): E_k ... E_1."""
    poses = np.tile(np.eye(4), (len(stamps_ns), 1, 1))
    for edge in edges:
        poses = edge.poses_at(stamps_ns) @ poses
    return poses


@dataclass
class _Link:
    """What one topic says about one child frame: its parent and samples, before they are checked."""

    parent: str
    topic: str
    static: bool
    samples: list[Sample] = field(default_factory=list)


class TfTree:
    """Static and dynamic edges; chains between any two frames of one tree."""

    def __init__(self) -> None:
        self._links: dict[str, dict[tuple[str, str, bool], _Link]] = {}  # child -> (parent, topic, static) -> link
        self._edges: dict[str, Edge] = {}

    # -- building --

    def add_sample(self, topic: str, sample: Sample, static: bool) -> None:
        """One transform as read from a TF message (``sample.child`` in ``sample.parent``)."""
        key = (sample.parent, topic, static)
        links = self._links.setdefault(sample.child, {})
        link = links.get(key)
        if link is None:
            link = links[key] = _Link(sample.parent, topic, static)
        link.samples.append(sample)
        self._edges.pop(sample.child, None)  # built again, with this sample, when next walked

    def add_static(self, parent: str, child: str, pose: np.ndarray, topic: str = "/tf_static") -> None:
        self.add_sample(topic, _pose_sample(0, parent, child, pose), static=True)

    def add_dynamic(self, parent: str, child: str, stamps_ns: np.ndarray, poses: np.ndarray, topic: str = "/tf") -> None:
        for stamp, pose in zip(np.asarray(stamps_ns, dtype=np.int64), poses):
            self.add_sample(topic, _pose_sample(int(stamp), parent, child, pose), static=False)

    # -- looking up --

    @property
    def frames(self) -> list[str]:
        named = set(self._links)
        for links in self._links.values():
            named.update(parent for parent, _, _ in links)
        return sorted(named)

    def parent_edge(self, child: str) -> Edge | None:
        """The edge to ``child``'s parent (None at a root); an error when it has two parents."""
        if child in self._edges:
            return self._edges[child]
        links = self._links.get(child)
        if not links:
            return None
        if len(links) > 1:
            named = ", ".join(sorted(f"'{link.parent}' on {link.topic}" for link in links.values()))
            raise TfError(f"frame '{child}' has {len(links)} parent transforms in the TF tree ({named})")
        link = next(iter(links.values()))
        samples = link.samples[-1:] if link.static else link.samples  # static: the latest replaces
        try:
            track = PoseTrack.from_samples(link.topic, samples)
        except PoseError as err:
            raise TfError(f"{link.topic} transform '{link.parent}' -> '{child}': {err}") from None
        edge = self._edges[child] = Edge(link.parent, child, link.topic, link.static, track)
        return edge

    def path_to_root(self, frame: str) -> tuple[Edge, ...]:
        """The edges from ``frame`` up to its tree's root (empty at a root or an unknown frame)."""
        path, error = self._walk_up(frame)
        if error is not None:
            raise error
        return path

    def _walk_up(self, frame: str) -> tuple[tuple[Edge, ...], TfError | None]:
        """The edges from ``frame`` upwards, as far as they are unambiguous, and what stopped the
        walk short of the root (two parents, a loop, a bad sample), if anything did."""
        path: list[Edge] = []
        seen = {frame}
        try:
            edge = self.parent_edge(frame)
            while edge is not None:
                if edge.parent in seen:
                    raise TfError(f"the TF tree has a loop through '{edge.parent}'")
                path.append(edge)
                seen.add(edge.parent)
                edge = self.parent_edge(edge.parent)
        except TfError as err:
            return tuple(path), err
        return tuple(path), None

    def root(self, frame: str) -> str:
        path = self.path_to_root(frame)
        return path[-1].parent if path else frame

    def chain(self, target: str, source: str) -> TfChain:
        """``target`` <- ``source`` through their common ancestor (tf2's lookupTransform walk).
        What lies above the common ancestor is never needed, so an ambiguity there is no error."""
        (up, up_error), (down, down_error) = self._walk_up(source), self._walk_up(target)
        source_line = [source, *(e.parent for e in up)]
        target_line = [target, *(e.parent for e in down)]
        common = next((f for f in source_line if f in set(target_line)), None)
        if common is None:
            if up_error is not None or down_error is not None:
                raise up_error or down_error  # type: ignore[misc]
            raise NotConnected(target, source, (target_line[-1], source_line[-1]))
        return TfChain(target, source, up[: source_line.index(common)], down[: target_line.index(common)])

    def lookup(self, target: str, source: str, stamps_ns: np.ndarray) -> np.ndarray:
        """(N, 4, 4) poses of ``source`` in ``target`` at ``stamps_ns``."""
        return self.chain(target, source).poses_at(stamps_ns)


def _pose_sample(stamp_ns: int, parent: str, child: str, pose: np.ndarray) -> Sample:
    pose = np.asarray(pose, dtype=np.float64)
    w, x, y, z = (float(v) for v in quaternion_from_matrix(pose[:3, :3]))
    tx, ty, tz = (float(v) for v in pose[:3, 3])
    return Sample(stamp_ns, stamp_ns, parent, (tx, ty, tz), (x, y, z, w), child)


__all__ = ["Edge", "NotConnected", "TfChain", "TfError", "TfTree"]
