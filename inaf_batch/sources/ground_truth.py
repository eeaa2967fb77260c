"""Ground truth from ROS messages: ``geometry_msgs/PoseStamped``, ``nav_msgs/Odometry`` or
``tf2_msgs/TFMessage`` samples, composed through the TF tree (``tf_tree``) into the pose of the
clouds' own frame and interpolated to the scan stamps.

- Samples. PoseStamped: ``pose`` at ``header.stamp`` in ``header.frame_id``; it names no child
  frame, so it is taken as the pose of the clouds' frame. Odometry: ``pose.pose`` at
  ``header.stamp`` in ``header.frame_id``, the pose of its ``child_frame_id`` (an empty one: the
  clouds' frame, as PoseStamped). TFMessage: every transform, ``child_frame_id`` in
  ``header.frame_id`` at ``header.stamp`` (leading '/' of frame names ignored). A zero header
  stamp on every sample of a track (a topic's poses, one TF edge) falls back to the log time.
- ``GroundTruth``: the pose track (of its child frame, in its fixed frame ``frame``) composed
  with the TF chain from that child to the clouds' frame (the identity when they are the same
  frame), or, for TF ground truth, the chain alone from the root of the clouds' tree. Every
  sample of a pose topic must name the same two frames.
- Samples are sorted by stamp; a repeated stamp keeps its first sample. A quaternion is
  normalised; a zero or non-finite one, or a non-finite position, is an error.
- Interpolation to a scan stamp between two samples: linear in the translation and SLERP
  (shortest arc) in the rotation; a stamp equal to a sample's takes that sample exactly. There is
  no extrapolation: the span is the overlap of the track's and of every /tf edge of the chain;
  scans outside it are an error naming the topic, the span and the frames that do lie inside it
  (see ``RosSource.gt_poses``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from inaf_batch.geometry.dual_quaternion import matrix_from_quaternion

if TYPE_CHECKING:  # tf_tree builds on PoseTrack: imported for the annotation only
    from inaf_batch.sources.tf_tree import TfChain

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
TF_MESSAGE_ROS1_TF = "tf/msg/tfMessage"  # ROS 1's pre-tf2 name of the same message
POSE_TYPES = (POSE_STAMPED, ODOMETRY)
TF_TYPES = (TF_MESSAGE, TF_MESSAGE_ROS1_TF)
GT_TYPES = (*POSE_TYPES, *TF_TYPES)


class PoseError(ValueError):
    """A ground-truth sample that cannot be used; the source adds the file and topic."""


def stamp_ns(header: object) -> int:
    stamp = header.stamp  # type: ignore[attr-defined]
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def strip_frame(frame_id: str) -> str:
    return frame_id[1:] if frame_id.startswith("/") else frame_id


@dataclass
class Sample:
    stamp_ns: int
    log_ns: int
    parent: str
    translation: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]  # x, y, z, w
    child: str = ""  # the frame it is the pose of; "" (PoseStamped): the clouds' frame


def _sample(header: object, log_ns: int, position: object, orientation: object, child: str = "") -> Sample:
    p, q = position, orientation
    return Sample(
        stamp_ns(header), log_ns, strip_frame(header.frame_id),  # type: ignore[attr-defined]
        (float(p.x), float(p.y), float(p.z)),  # type: ignore[attr-defined]
        (float(q.x), float(q.y), float(q.z), float(q.w)),  # type: ignore[attr-defined]
        strip_frame(child),
    )


def samples_from_message(msgtype: str, msg: object, log_ns: int) -> list[Sample]:
    """The ground-truth samples one message carries (TF: every transform, each with its child)."""
    if msgtype == POSE_STAMPED:
        return [_sample(msg.header, log_ns, msg.pose.position, msg.pose.orientation)]  # type: ignore[attr-defined]
    if msgtype == ODOMETRY:
        pose = msg.pose.pose  # type: ignore[attr-defined]
        return [_sample(msg.header, log_ns, pose.position, pose.orientation, msg.child_frame_id)]  # type: ignore[attr-defined]
    if msgtype in TF_TYPES:
        return [
            _sample(t.header, log_ns, t.transform.translation, t.transform.rotation, t.child_frame_id)
            for t in msg.transforms  # type: ignore[attr-defined]
        ]
    raise PoseError(f"{msgtype} is not a ground-truth type ({', '.join(GT_TYPES)})")


@dataclass(frozen=True)
class PoseTrack:
    """Ground-truth samples of one topic, sorted by stamp, stamps unique."""

    topic: str
    frame: str
    stamps_ns: np.ndarray  # (M,) int64
    translations: np.ndarray  # (M, 3)
    quaternions: np.ndarray  # (M, 4) x, y, z, w, unit
    child: str = ""  # the frame whose pose it is ("": the clouds' frame)

    @classmethod
    def from_samples(cls, topic: str, samples: list[Sample]) -> "PoseTrack":
        if not samples:
            raise PoseError("no ground-truth samples")
        frames = {(s.parent, s.child) for s in samples}
        if len(frames) > 1:  # one track mixing frames would be a silently wrong trajectory
            named = sorted(f"'{parent}' -> '{child}'" for parent, child in frames)
            raise PoseError(f"samples in {len(frames)} different frame pairs: {', '.join(named[:4])}{', ...' if len(named) > 4 else ''}")
        stamps = np.array([s.stamp_ns for s in samples], dtype=np.int64)
        if not stamps.any():
            stamps = np.array([s.log_ns for s in samples], dtype=np.int64)
        translations = np.array([s.translation for s in samples], dtype=np.float64)
        quaternions = np.array([s.quaternion for s in samples], dtype=np.float64)
        order = np.argsort(stamps, kind="stable")
        stamps, translations, quaternions = stamps[order], translations[order], quaternions[order]
        first = np.concatenate([[True], stamps[1:] != stamps[:-1]])
        stamps, translations, quaternions = stamps[first], translations[first], quaternions[first]
        bad = ~np.all(np.isfinite(translations), axis=1)
        if bad.any():
            raise PoseError(f"sample at {stamps[bad][0] * 1e-9:.9f} s has a non-finite position")
        norms = np.linalg.norm(quaternions, axis=1)
        bad = ~np.isfinite(norms) | (norms < 1e-6)
        if bad.any():
            raise PoseError(f"sample at {stamps[bad][0] * 1e-9:.9f} s has a zero or non-finite quaternion")
        frame = samples[0].parent or "world"
        return cls(topic, frame, stamps, translations, quaternions / norms[:, None], samples[0].child)

    @property
    def span_ns(self) -> tuple[int, int]:
        return int(self.stamps_ns[0]), int(self.stamps_ns[-1])

    def covers(self, stamps_ns: np.ndarray) -> np.ndarray:
        return within(self.span_ns, stamps_ns)

    def interpolate(self, stamps_ns: np.ndarray) -> np.ndarray:
        """(N, 4, 4) poses at ``stamps_ns`` (all within the span: check with ``covers``)."""
        stamps_ns = checked_stamps(self.span_ns, stamps_ns)
        m = len(self.stamps_ns)
        upper = np.clip(np.searchsorted(self.stamps_ns, stamps_ns, side="left"), 0, m - 1)
        exact = self.stamps_ns[upper] == stamps_ns
        lower = np.where(exact, upper, np.maximum(upper - 1, 0))
        dt = (self.stamps_ns[upper] - self.stamps_ns[lower]).astype(np.float64)
        f = np.where(exact | (dt == 0), 0.0, (stamps_ns - self.stamps_ns[lower]).astype(np.float64) / np.where(dt == 0, 1.0, dt))

        t = self.translations[lower] + f[:, None] * (self.translations[upper] - self.translations[lower])
        q = _slerp(self.quaternions[lower], self.quaternions[upper], f)
        poses = np.tile(np.eye(4), (len(stamps_ns), 1, 1))
        poses[:, :3, :3] = matrix_from_quaternion(q[:, [3, 0, 1, 2]])
        poses[:, :3, 3] = t
        return poses


@dataclass(frozen=True)
class GroundTruth:
    """The pose of the clouds' frame in the fixed frame ``frame``: a pose track (of its child
    frame) followed by the TF chain from that child to the clouds' frame; or, for TF ground
    truth (``track`` None), the chain alone, from the root of the clouds' tree."""

    topic: str
    frame: str
    cloud_frame: str
    chain: TfChain
    track: PoseTrack | None = None

    @property
    def label(self) -> str:
        """The topic, and the /tf edges whose spans bound it with the pose track's."""
        dynamic = self.chain.dynamic_edges
        if self.track is None or not dynamic:
            return self.topic
        return f"{self.topic} with {', '.join(sorted({e.topic for e in dynamic}))} ('{self.chain.target}' -> '{self.chain.source}')"

    @property
    def span_ns(self) -> tuple[int, int]:
        spans = [e.track.span_ns for e in self.chain.dynamic_edges]
        if self.track is not None:
            spans.append(self.track.span_ns)
        if not spans:  # static all the way: any time
            return int(np.iinfo(np.int64).min), int(np.iinfo(np.int64).max)
        return max(low for low, _ in spans), min(high for _, high in spans)

    def covers(self, stamps_ns: np.ndarray) -> np.ndarray:
        return within(self.span_ns, stamps_ns)

    def interpolate(self, stamps_ns: np.ndarray) -> np.ndarray:
        """(N, 4, 4) poses of the clouds' frame at ``stamps_ns`` (all within the span)."""
        stamps_ns = checked_stamps(self.span_ns, stamps_ns)
        to_cloud = self.chain.poses_at(stamps_ns)
        return to_cloud if self.track is None else self.track.interpolate(stamps_ns) @ to_cloud


def within(span_ns: tuple[int, int], stamps_ns: np.ndarray) -> np.ndarray:
    low, high = span_ns
    return (stamps_ns >= low) & (stamps_ns <= high)


def checked_stamps(span_ns: tuple[int, int], stamps_ns: np.ndarray) -> np.ndarray:
    """The stamps as int64 ns, all inside the span (interpolation never extrapolates)."""
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    if not within(span_ns, stamps_ns).all():
        raise PoseError("a stamp outside the ground truth's span")
    return stamps_ns


def _slerp(q0: np.ndarray, q1: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Shortest-arc spherical interpolation of unit quaternions, row by row; f = 0 gives q0."""
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0.0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    small = theta < 1e-9
    sin_theta = np.where(small, 1.0, np.sin(theta))
    w0 = np.where(small, 1.0 - f, np.sin((1.0 - f) * theta) / sin_theta)
    w1 = np.where(small, f, np.sin(f * theta) / sin_theta)
    q = w0[:, None] * q0 + w1[:, None] * q1
    q = np.where((f == 0.0)[:, None], q0, q)
    return q / np.linalg.norm(q, axis=1, keepdims=True)
