"""ROS logs as sources: a bare ``.mcap``, ROS 1 ``.bag`` files (one, a list, or a folder of them:
several bags of one drive are merged by time) and a ROS 2 bag folder (``metadata.yaml`` with
sqlite3 or mcap storage). Same interface as ``KittiSource``.

Who reads what:

- ``.mcap`` (``McapSource``): the ``mcap`` library reads the records (chunk CRCs checked; an
  unindexed file is scanned), rosbags' typestore deserialises the payloads from the file's own
  schemas: message encoding ``cdr`` (``ros2msg``/``ros2idl`` schemas, profile "ros2") and
  ``ros1`` (``ros1msg`` schemas, profile "ros1"). rosbags' ``AnyReader`` is not used here: it
  refuses any profile but "ros2".
- ROS 1 bags (``Bag1Source``) and ROS 2 bag folders (``Bag2Source``): rosbags' ``AnyReader``
  (ROS 2 bags without embedded definitions fall back to the ROS 2 Humble types).

Rules:

- Topic: the ``sensor_msgs/PointCloud2`` topic when there is one; with several, ``topic`` must
  name one (the error lists them). A named topic may omit the leading '/'.
- Stamps: each cloud's header stamp; when every cloud's header stamp is zero, the log time. A
  log where only some are zero is an error. Frames are numbered 0..N-1 in stamp order (ties in log
  order); ``frames`` selects among them as in ``KittiSource``.
- Ground truth (see ``ground_truth`` and ``tf_tree``): ``gt_topic`` names a PoseStamped,
  Odometry or TFMessage topic; "" or "none" means no ground truth. Unnamed, it is guessed: the
  one PoseStamped or Odometry topic; when there is none, the one TFMessage topic (a topic whose
  name holds "tf_static" is static, never a candidate) whose tree, with the static topics,
  reaches the cloud's frame through at least one of its time-stamped transforms; no candidate ->
  no ground truth; several -> an error listing them. The ground truth is always the pose of the
  cloud's own frame (the first cloud's ``header.frame_id``), so ``sensor_to_gt`` is the identity:
  - PoseStamped: its pose, taken as the cloud frame's (it names no child frame), in its
    ``header.frame_id``;
  - Odometry: the pose of its ``child_frame_id`` in its ``header.frame_id``, composed with the TF
    chain from that child to the cloud's frame over every TF topic of the log (``/tf`` and
    ``/tf_static``: the LiDAR's extrinsic); an empty or equal child needs no chain; a child the
    tree does not connect to the cloud's frame is an error naming both frames;
  - a TF topic: the pose of the cloud's frame in the root of its tree (``odom``, ``map``, ...)
    through that topic and the static topics.
  ``gt_frame`` is that fixed frame ("world" when empty). It is interpolated to the scan stamps
  (linear + SLERP, each /tf edge of a chain too); a selected scan outside the ground truth's time
  span is an error that names the topic, the span and the ``--frames`` range that lies inside it
  (nothing is dropped or extrapolated behind the user's back).
- Streaming: the first pass (``stamps``, ``gt_poses``, ``validate``) reads every message of the
  cloud and ground-truth topics but decodes no points (each cloud's layout and size are checked,
  so a malformed cloud fails ``validate()``); ``scans()`` reads the log again and decodes one
  cloud at a time. A cloud logged out of stamp order is held (raw) until its turn.
- Non-finite points are dropped by the decoder; ``dropped_nonfinite`` counts them (for the last
  ``scans()`` pass) and ``time_rules`` counts how each cloud's per-point time was read.
- Errors: every failure of the readers (corrupt, truncated, random bytes, unknown encoding) and
  of the decoder becomes an ``InputError`` naming the file (and the topic and the message index
  in log order where there is one)."""

from __future__ import annotations

import hashlib
from collections import Counter
from collections.abc import Iterator, Sequence
from contextlib import closing, contextmanager
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from inaf_batch.errors import InputError
from inaf_batch.sources.base import FrameSelection, Scan
from inaf_batch.sources.ground_truth import (GT_TYPES, ODOMETRY, POSE_TYPES, TF_TYPES, GroundTruth, PoseError, PoseTrack, Sample,
                                             samples_from_message, stamp_ns, strip_frame)
from inaf_batch.sources.pointcloud2 import CloudError, check, decode
from inaf_batch.sources.ros_log_readers import (SUPPORTED_ENCODINGS, McapLog, RawMessage, RosbagsLog, TopicInfo,
                                                 normalise_msgtype, one_line, rephrased)
from inaf_batch.sources.tf_tree import NotConnected, TfChain, TfError, TfTree

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
BAG1_MAGIC = b"#ROSBAG V2.0\n"
NO_GT = ("", "none")


def is_static_tf(topic: str) -> bool:
    """/tf_static (and namespaced ones, /robot/tf_static): time-invariant transforms."""
    return "tf_static" in topic


# --- The source ---------------------------------------------------------------------------------


@dataclass
class _Index:
    stamps_ns: np.ndarray  # (N,) int64, by frame (stamp order)
    rank: np.ndarray  # (N,) frame number of the k-th cloud in log order
    stamp_source: str  # "header" or "log time"
    frame_id: str
    gt: GroundTruth | None
    gt_topic: str | None


def _ranges(frames: Sequence[int]) -> str:
    out, start, prev = [], None, None
    for f in frames:
        if start is None:
            start = prev = f
        elif f == prev + 1:
            prev = f
        else:
            out.append(f"{start}" if start == prev else f"{start}-{prev}")
            start = prev = f
    if start is not None:
        out.append(f"{start}" if start == prev else f"{start}-{prev}")
    return ", ".join(out[:4]) + (", ..." if len(out) > 4 else "")


@dataclass
class _TopicChoice:
    cloud: str
    gt: str | None  # a named topic, a guessed pose topic, or None (guess among tf_candidates, or none)
    tf_candidates: list[str] = field(default_factory=list)  # the dynamic TF topics, when guessing
    tree_topics: list[str] = field(default_factory=list)  # the TF topics read into the TF tree


class RosSource:
    """A PointCloud2 topic of a ROS log, with optional ground truth; see the module's rules."""

    format = "ros"
    gt_guessed = False

    def __init__(self, log: McapLog | RosbagsLog, topic: str | None = None, gt_topic: str | None = None,
                 frames: FrameSelection = FrameSelection()) -> None:
        self.log = log
        self.selection = frames
        self.gt_request = gt_topic
        self.dropped_nonfinite = 0
        self.time_rules: Counter[str] = Counter()
        self._choice = self._choose_topics(topic, gt_topic)

    # -- topics --

    def _describe(self, names: Sequence[str]) -> str:
        topics = self.log.topics

        def one(n: str) -> str:
            info = topics[n]
            count = "" if info.count is None else f", {info.count} messages"
            return f"{n} ({info.msgtype or 'unknown type'}{count})"

        return "; ".join(one(n) for n in names) or "none"

    def _match(self, name: str) -> str | None:
        topics = self.log.topics
        if name in topics:
            return name
        if not name.startswith("/") and f"/{name}" in topics:
            return f"/{name}"
        return None

    def _choose_topics(self, topic: str | None, gt_topic: str | None) -> _TopicChoice:
        log, topics = self.log, self.log.topics
        if not topics or all(t.count == 0 for t in topics.values()):
            raise InputError(log.path, f"empty {log.kind}: no messages" if topics else f"empty {log.kind}: no topics, no messages")
        clouds = [n for n, t in topics.items() if t.msgtype == POINTCLOUD2]
        listing = f"PointCloud2 topics: {', '.join(clouds) or 'none'}"
        if topic is not None:
            name = self._match(topic)
            if name is None:
                raise InputError(log.path, f"no topic '{topic}' ({listing})")
            if topics[name].msgtype != POINTCLOUD2:
                raise InputError(log.path, f"topic {name} is {topics[name].msgtype or 'of unknown type'}, not {POINTCLOUD2} ({listing})")
        elif not clouds:
            raise InputError(log.path, f"no {POINTCLOUD2} topic (topics: {self._describe(list(topics))})")
        elif len(clouds) > 1:
            raise InputError(log.path, f"several PointCloud2 topics: {self._describe(clouds)}; choose one with --topic")
        else:
            name = clouds[0]
        info = topics[name]
        if info.encoding not in SUPPORTED_ENCODINGS:
            raise InputError(log.path, f"topic {name}: unknown message encoding '{info.encoding}' (readable: {', '.join(SUPPORTED_ENCODINGS)})")
        if info.count == 0:
            raise InputError(log.path, f"topic {name} has no messages")

        gt_candidates = [n for n, t in topics.items() if t.msgtype in GT_TYPES and t.count != 0]
        tf_topics = [n for n in gt_candidates if topics[n].msgtype in TF_TYPES and topics[n].encoding in SUPPORTED_ENCODINGS]
        statics = [n for n in tf_topics if is_static_tf(n)]
        if gt_topic is not None:
            if gt_topic.strip().lower() in NO_GT:
                return _TopicChoice(name, None)
            gt = self._match(gt_topic)
            if gt is None or topics[gt].msgtype not in GT_TYPES:
                what = f"no topic '{gt_topic}'" if gt is None else f"topic {gt} is {topics[gt].msgtype or 'of unknown type'}"
                raise InputError(log.path, f"{what}, not a ground-truth topic ({', '.join(GT_TYPES)}; candidates: {self._describe(gt_candidates)})")
            if topics[gt].encoding not in SUPPORTED_ENCODINGS:
                raise InputError(log.path, f"topic {gt}: unknown message encoding '{topics[gt].encoding}'")
            if topics[gt].msgtype in TF_TYPES:
                return _TopicChoice(name, gt, tree_topics=list(dict.fromkeys([gt, *statics])))
            return _TopicChoice(name, gt, tree_topics=tf_topics if topics[gt].msgtype == ODOMETRY else [])
        poses = [n for n in gt_candidates if topics[n].msgtype in POSE_TYPES and topics[n].encoding in SUPPORTED_ENCODINGS]
        if len(poses) > 1:
            raise InputError(log.path, f"several ground-truth topics: {self._describe(poses)}; choose one with --gt-topic (or --gt-topic none)")
        self.gt_guessed = True
        if poses:
            return _TopicChoice(name, poses[0], tree_topics=tf_topics if topics[poses[0]].msgtype == ODOMETRY else [])
        dynamic = [n for n in tf_topics if not is_static_tf(n)]
        return _TopicChoice(name, None, dynamic, tf_topics if dynamic else [])

    @property
    def topic(self) -> str:
        return self._choice.cloud

    @property
    def gt_topic(self) -> str | None:
        return self._index.gt_topic

    # -- the index pass --

    def _deserialize(self, raw: RawMessage, k: int) -> Any:
        with rephrased(raw.file, f"{raw.topic} message {k}: cannot be decoded"):
            return raw.deserialize()

    @contextmanager
    def _index_messages(self, topics: list[str]) -> Iterator[Iterator[RawMessage]]:
        """The index pass's messages: an indexed MCAP's clouds as heads only, else all whole."""
        heads = self.log.heads(topics, self.topic) if isinstance(self.log, McapLog) else None
        if heads is not None:
            yield iter(heads)
            return
        with closing(self.log.messages(topics)) as messages:
            yield messages

    @cached_property
    def _index(self) -> _Index:
        cloud, choice, topics = self.topic, self._choice, self.log.topics
        gt_topics = list(dict.fromkeys([*([choice.gt] if choice.gt is not None else []), *choice.tree_topics]))
        stamps: list[int] = []
        logs: list[int] = []
        frame_id: str | None = None  # the first cloud's (log order)
        samples: dict[str, list[Sample]] = {t: [] for t in gt_topics}
        counts: Counter[str] = Counter()
        with self._index_messages([cloud, *gt_topics]) as messages:
            for raw in messages:
                k = counts[raw.topic]
                counts[raw.topic] += 1
                if raw.topic == cloud:
                    head = raw.cloud_head(k)
                    try:
                        check(head.fields, head.point_step, head.row_step, head.width, head.height, head.is_bigendian, head.data_length)
                    except CloudError as err:
                        raise InputError(raw.file, f"{cloud} message {k}: {err.problem}") from None
                    stamps.append(head.stamp_ns)
                    logs.append(raw.log_ns)
                    if frame_id is None:
                        frame_id = strip_frame(head.frame_id)
                else:
                    msg = self._deserialize(raw, k)
                    try:
                        samples[raw.topic].extend(samples_from_message(topics[raw.topic].msgtype or "", msg, raw.log_ns))
                    except (AttributeError, TypeError, ValueError) as err:
                        raise InputError(raw.file, f"{raw.topic} message {k}: not a usable pose ({one_line(err)})") from None
        if not stamps:
            raise InputError(self.log.path, f"topic {cloud} has no messages")

        header = np.asarray(stamps, dtype=np.int64)
        zero = header == 0
        if zero.all():
            all_stamps, source = np.asarray(logs, dtype=np.int64), "log time"
        elif zero.any():
            first = int(np.flatnonzero(zero)[0])
            raise InputError(self.log.path, f"{cloud}: {int(zero.sum())} of {len(header)} clouds have a zero header stamp (first: message {first})")
        else:
            all_stamps, source = header, "header"
        order = np.argsort(all_stamps, kind="stable")  # frame f is the order[f]-th cloud in log order
        rank = np.empty(len(order), dtype=np.int64)
        rank[order] = np.arange(len(order))

        gt = self._ground_truth(samples, frame_id or "")
        return _Index(all_stamps[order], rank, source, frame_id or "", gt, None if gt is None else gt.topic)

    # -- ground truth: the pose of the clouds' frame --

    def _ground_truth(self, samples: dict[str, list[Sample]], cloud_frame: str) -> GroundTruth | None:
        choice, topics = self._choice, self.log.topics
        if choice.gt is None:
            return self._guessed_tf_ground_truth(samples, cloud_frame)
        if topics[choice.gt].msgtype in TF_TYPES:
            tree = self._tf_tree(choice.tree_topics, samples)
            gt = self._tf_ground_truth(choice.gt, tree, cloud_frame)
            if gt is None:
                raise InputError(self.log.path, f"ground-truth topic {choice.gt} has no transform to the clouds' frame '{cloud_frame}' "
                                                f"({self._no_motion(tree, cloud_frame)})")
            return gt
        if not samples[choice.gt]:
            raise InputError(self.log.path, f"ground-truth topic {choice.gt} has no messages")
        return self._pose_ground_truth(choice.gt, samples, cloud_frame)

    def _tf_tree(self, names: Sequence[str], samples: dict[str, list[Sample]]) -> TfTree:
        tree = TfTree()
        for name in names:
            static = is_static_tf(name)
            for sample in samples[name]:
                tree.add_sample(name, sample, static)
        return tree

    def _tf_ground_truth(self, topic: str, tree: TfTree, cloud_frame: str) -> GroundTruth | None:
        """The clouds' frame in its tree's root; None when no time-stamped edge moves it there."""
        try:
            path = tree.path_to_root(cloud_frame)
        except TfError as err:
            raise InputError(self.log.path, f"ground-truth topic {topic}: {err}") from None
        if all(edge.static for edge in path):
            return None
        root = path[-1].parent
        return GroundTruth(topic, root or "world", cloud_frame, TfChain(root, cloud_frame, path))

    def _guessed_tf_ground_truth(self, samples: dict[str, list[Sample]], cloud_frame: str) -> GroundTruth | None:
        """The one TF topic that moves the clouds' frame. A log whose /tf moves other frames only
        is an error, not a silent run without metrics: the extrinsic is likely missing."""
        statics = [t for t in self._choice.tree_topics if is_static_tf(t)]
        present = [t for t in self._choice.tf_candidates if samples[t]]
        found = [gt for gt in (self._tf_ground_truth(t, self._tf_tree([t, *statics], samples), cloud_frame) for t in present)
                 if gt is not None]
        if len(found) > 1:
            raise InputError(self.log.path, f"several ground-truth topics carry transforms to '{cloud_frame}': "
                                            f"{', '.join(gt.topic for gt in found)}; choose one with --gt-topic (or --gt-topic none)")
        if present and not found:
            tree = self._tf_tree(self._choice.tree_topics, samples)
            raise InputError(self.log.path, f"{', '.join(present)} {'does' if len(present) == 1 else 'do'} not move the clouds' frame '{cloud_frame}' "
                                            f"({self._no_motion(tree, cloud_frame)}); name the ground truth with --gt-topic, "
                                            "or run with --gt-topic none")
        return found[0] if found else None

    def _pose_ground_truth(self, topic: str, samples: dict[str, list[Sample]], cloud_frame: str) -> GroundTruth:
        """PoseStamped or Odometry: the track of its child frame, then the TF chain to the clouds'."""
        try:
            track = PoseTrack.from_samples(topic, samples[topic])
        except PoseError as err:
            raise InputError(self.log.path, f"ground-truth topic {topic}: {err}") from None
        child = track.child or cloud_frame  # PoseStamped names no child: the clouds' frame
        if child == cloud_frame:
            return GroundTruth(topic, track.frame, cloud_frame, TfChain.identity(cloud_frame), track)
        tree = self._tf_tree(self._choice.tree_topics, samples)
        try:
            chain = tree.chain(child, cloud_frame)
        except NotConnected:
            raise InputError(self.log.path, f"ground truth {topic} is the pose of '{child}' (in '{track.frame}'), the clouds are in "
                                            f"'{cloud_frame}', and no TF chain connects '{child}' to '{cloud_frame}' ({self._tf_listing(tree)}); "
                                            "log the extrinsic on /tf_static, or run with --gt-topic none") from None
        except TfError as err:
            raise InputError(self.log.path, f"ground truth {topic}: the TF chain from '{child}' to the clouds' frame '{cloud_frame}': {err}") from None
        return GroundTruth(topic, track.frame, cloud_frame, chain, track)

    def _tf_listing(self, tree: TfTree) -> str:
        if not self._choice.tree_topics:
            return "the log has no /tf or /tf_static"
        frames = tree.frames
        named = ", ".join(frames[:8]) + (f", ... ({len(frames)} frames)" if len(frames) > 8 else "")
        return f"frames on {', '.join(self._choice.tree_topics)}: {named or 'none'}"

    def _no_motion(self, tree: TfTree, cloud_frame: str) -> str:
        """Why the TF tree gives the clouds' frame no motion, for an error message."""
        try:
            if tree.parent_edge(cloud_frame) is None:
                return f"'{cloud_frame}' is not a child frame there; {self._tf_listing(tree)}"
            return f"it reaches its root '{tree.root(cloud_frame)}' through static transforms only"
        except TfError as err:
            return str(err)

    # -- the Source interface --

    @cached_property
    def _selected(self) -> range:
        frames = self.selection.indices(len(self._index.stamps_ns))
        if len(frames) == 0:
            raise InputError(self.log.path, f"--frames {self.selection} selects no scan of {len(self._index.stamps_ns)} on {self.topic}")
        return frames

    @property
    def name(self) -> str:
        return f"{self.format}-{Path(self.log.path).stem}"

    @property
    def frame_ids(self) -> np.ndarray:
        return np.asarray(list(self._selected), dtype=np.int32)

    @property
    def stamps_ns(self) -> np.ndarray:
        return self._index.stamps_ns[self._selected.start : self._selected.stop]

    @cached_property
    def stamps(self) -> np.ndarray:
        return self.stamps_ns.astype(np.float64) / 1e9

    @property
    def stamp_source(self) -> str:
        return self._index.stamp_source

    @property
    def frame_id(self) -> str:
        return self._index.frame_id

    @property
    def sensor_to_gt(self) -> np.ndarray:
        return np.eye(4)

    @property
    def gt_frame(self) -> str:
        gt = self._index.gt
        return "world" if gt is None else gt.frame

    @cached_property
    def gt_poses(self) -> np.ndarray | None:
        gt = self._index.gt
        if gt is None:
            return None
        stamps = self.stamps_ns
        inside = gt.covers(stamps)
        if not inside.all():
            low, high = gt.span_ns
            outside = [int(f) for f in self.frame_ids[~inside]]
            everywhere = np.flatnonzero(gt.covers(self._index.stamps_ns))
            hint = (f"frames {everywhere[0]}:{everywhere[-1] + 1} lie inside it (--frames {everywhere[0]}:{everywhere[-1] + 1})"
                    if everywhere.size else "no scan lies inside it")
            raise InputError(self.log.path, f"ground truth {gt.label} spans {low / 1e9:.6f}..{high / 1e9:.6f} s but "
                                            f"{len(outside)} selected scans lie outside it (frames {_ranges(outside)}); {hint}")
        return gt.interpolate(stamps)

    def validate(self) -> None:
        """One pass over the log now (stamps, cloud layouts, ground truth), so a bad message fails
        before any scan is processed."""
        _ = self.stamps, self.gt_poses

    def fingerprint(self) -> str:
        """Names, sizes and modification times of the log's files, the topic, the ground-truth
        request and the selection. The rules that read the ground truth are code: the ingest key
        holds the digest of this module and of those it imports."""
        digest = hashlib.sha256(f"{self.format}|{self.topic}|{self.gt_request}|{self.selection}".encode())
        for path in self.log.files:
            if path.is_file():
                stat = path.stat()
                digest.update(f"{path.name}|{stat.st_size}|{stat.st_mtime_ns}\n".encode())
        return digest.hexdigest()

    def scans(self) -> Iterator[Scan]:
        index, selected = self._index, self._selected
        wanted = np.zeros(len(index.rank), dtype=bool)
        wanted[selected.start : selected.stop] = True
        self.dropped_nonfinite = 0
        self.time_rules = Counter()
        pending: dict[int, tuple[int, RawMessage]] = {}
        next_frame = selected.start
        with closing(self.log.messages([self.topic])) as messages:
            for k, raw in enumerate(messages):
                if k >= len(index.rank):
                    raise InputError(raw.file, f"{self.topic}: more messages than in the first pass (did the file change?)")
                frame = int(index.rank[k])
                if not wanted[frame]:
                    continue
                pending[frame] = (k, raw)  # raw, until its turn (clouds logged out of stamp order)
                while next_frame in pending:
                    yield self._scan(next_frame, *pending.pop(next_frame))
                    next_frame += 1
                if next_frame >= selected.stop:
                    return
        raise InputError(self.log.path, f"{self.topic}: fewer messages than in the first pass (did the file change?)")

    def _scan(self, frame: int, k: int, raw: RawMessage) -> Scan:
        msg = self._deserialize(raw, k)
        expected = int(self._index.stamps_ns[frame])
        try:
            stamp = stamp_ns(msg.header) if self._index.stamp_source == "header" else raw.log_ns
            if stamp != expected:
                raise InputError(raw.file, f"{self.topic} message {k}: stamp differs from the first pass (did the file change?)")
            cloud = decode(msg.fields, msg.point_step, msg.row_step, msg.width, msg.height, msg.is_bigendian, msg.data, stamp_ns=stamp)
        except CloudError as err:
            raise InputError(raw.file, f"{self.topic} message {k}: {err.problem}") from None
        except (AttributeError, TypeError) as err:
            raise InputError(raw.file, f"{self.topic} message {k}: not a PointCloud2 ({one_line(err)})") from None
        self.dropped_nonfinite += cloud.dropped
        if cloud.time_field is not None:
            self.time_rules[f"{cloud.time_field}: {cloud.time_rule}"] += 1
        return Scan(frame=frame, stamp=expected / 1e9, points=cloud.points, point_time=cloud.point_time)


class McapSource(RosSource):
    """A bare ``.mcap`` file (profile ros2 or ros1)."""

    format = "mcap"

    def __init__(self, path: Path | str, topic: str | None = None, gt_topic: str | None = None,
                 frames: FrameSelection = FrameSelection()) -> None:
        super().__init__(McapLog(Path(path)), topic, gt_topic, frames)



def bag_files(path: Path | str | Sequence[Path | str]) -> tuple[list[Path], Path]:
    """ROS 1 bag paths from one .bag, a list of them or a folder of them; and the path to name in
    errors about the whole log (the file, the folder, or the first of a list)."""
    if isinstance(path, (str, Path)):
        path = Path(path)
        if path.is_dir():
            bags = sorted(p for p in path.iterdir() if p.suffix == ".bag" and p.is_file())
            if not bags:
                raise InputError(path, "no ROS 1 bags (*.bag) in this folder")
            bag_files(bags)  # the checks of each file
            return bags, path
        paths = [path]
    else:
        paths = [Path(p) for p in path]
        if not paths:
            raise InputError("(no paths)", "no ROS 1 bags given")
    for p in paths:
        if not p.exists():
            raise InputError(p, "no such file")
        if not p.is_file():
            raise InputError(p, "not a file")
        if p.suffix != ".bag":
            raise InputError(p, "not a ROS 1 bag (*.bag)")
        if p.stat().st_size == 0:
            raise InputError(p, "empty file (0 bytes), not a ROS 1 bag")
        with open(p, "rb") as stream:
            head = stream.read(len(BAG1_MAGIC))
        if head != BAG1_MAGIC:
            if head.startswith(b"#ROSBAG V"):
                raise InputError(p, f"ROS 1 bag format {head[9:].decode(errors='replace').strip()} is not readable (only 2.0)")
            raise InputError(p, "not a ROS 1 bag (it does not start with '#ROSBAG V2.0')")
    if len(set(paths)) != len(paths):
        raise InputError(paths[0], "the same bag is given twice")
    return paths, paths[0]


class Bag1Source(RosSource):
    """One ROS 1 ``.bag``, a list of them or a folder of them (one drive, merged by time)."""

    format = "rosbag1"

    def __init__(self, path: Path | str | Sequence[Path | str], topic: str | None = None, gt_topic: str | None = None,
                 frames: FrameSelection = FrameSelection()) -> None:
        paths, label = bag_files(path)
        super().__init__(RosbagsLog(paths, "ROS 1 bag" if len(paths) == 1 else "ROS 1 bag set", label, paths), topic, gt_topic, frames)


class Bag2Source(RosSource):
    """A ROS 2 bag folder (``metadata.yaml`` plus .db3 or .mcap files)."""

    format = "rosbag2"

    def __init__(self, path: Path | str, topic: str | None = None, gt_topic: str | None = None,
                 frames: FrameSelection = FrameSelection()) -> None:
        folder = Path(path)
        if folder.is_file() and (folder.parent / "metadata.yaml").is_file():  # metadata.yaml or a storage file in the bag
            folder = folder.parent
        if not folder.is_dir():
            raise InputError(folder, "no such folder" if not folder.exists() else "not a ROS 2 bag folder (a folder with metadata.yaml)")
        if not (folder / "metadata.yaml").is_file():
            raise InputError(folder, "not a ROS 2 bag folder (no metadata.yaml)")
        files = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
        super().__init__(RosbagsLog([folder], "ROS 2 bag", folder, files), topic, gt_topic, frames)

    @property
    def name(self) -> str:
        return f"rosbag2-{Path(self.log.path).name}"


__all__ = ["POINTCLOUD2", "Bag1Source", "Bag2Source", "McapSource", "RosSource", "TopicInfo", "bag_files", "normalise_msgtype"]
