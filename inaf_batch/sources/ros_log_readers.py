"""The two readers of ROS logs behind the sources: a bare MCAP through the ``mcap`` library
(``McapLog``: chunk CRCs checked, an unindexed file scanned, payloads deserialised by rosbags'
typestores from the file's own schemas, CDR or ROS 1), and ROS 1 bags and ROS 2 bag folders
through rosbags' ``AnyReader`` (``RosbagsLog``). Both list the topics (``TopicInfo``) and yield
raw messages in log order (``RawMessage``), deserialised only when asked; every failure of the
libraries becomes an ``InputError`` naming the file."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from contextlib import closing, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from inaf_batch.errors import InafError, InputError
from inaf_batch.io.prefetch import prefetch
from inaf_batch.sources.mcap_heads import CloudHead, HeadError, chunk_messages, chunks_in_time_order, iter_heads, parse_cloud_head, read_chunk

SUPPORTED_ENCODINGS = ("cdr", "ros1")
MCAP_MAGIC = b"\x89MCAP0\r\n"

# tf2_msgs/TFMessage is not in rosbags' ROS 1 Noetic store; this is its ROS 1 definition.
_TF_MESSAGE_ROS1 = "geometry_msgs/TransformStamped[] transforms\n"


def normalise_msgtype(name: str) -> str:
    """'pkg/Name' (ROS 1, ros1msg schemas) and 'pkg/msg/Name' -> 'pkg/msg/Name'."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


def one_line(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) <= 200 else text[:197] + "..."


@contextmanager
def rephrased(path: object, what: str) -> Iterator[None]:
    """Any exception of a third-party reader -> InputError(path, f"{what}: {reason}")."""
    try:
        yield
    except InafError:
        raise
    except MemoryError:
        raise InputError(path, f"{what}: a record is too large to load (corrupt length?)") from None
    except Exception as err:  # noqa: BLE001 - mcap/rosbags raise anything on a corrupt file
        raise InputError(path, f"{what}: {one_line(err)}") from None


@dataclass(frozen=True)
class TopicInfo:
    name: str
    msgtype: str | None  # normalised 'pkg/msg/Name'; None when the topic's connections disagree
    count: int | None  # messages, when the log's index says
    encoding: str  # message encoding: cdr, ros1, ...


@dataclass(frozen=True)
class RawMessage:
    topic: str
    log_ns: int
    file: Path
    deserialize: Callable[[], Any]  # -> the message object (attributes as in the .msg)
    head: CloudHead | None = None  # a cloud read only up to its points (the MCAP index pass)

    def cloud_head(self, k: int) -> CloudHead:
        """The cloud's head: parsed from the prefix, or from the deserialised message."""
        if self.head is not None:
            return self.head
        with rephrased(self.file, f"{self.topic} message {k}: cannot be decoded"):
            msg = self.deserialize()
        try:
            return CloudHead.of(msg)
        except (AttributeError, TypeError) as err:
            raise InputError(self.file, f"{self.topic} message {k}: not a PointCloud2 ({one_line(err)})") from None


def _ros1_default_store() -> Any:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    if "tf2_msgs/msg/TFMessage" not in store.types:
        store.register(get_types_from_msg(_TF_MESSAGE_ROS1, "tf2_msgs/msg/TFMessage"))
    return store


def _ros2_default_store() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


class McapLog:
    """A bare MCAP file through the ``mcap`` library; payloads through rosbags' typestores."""

    kind = "MCAP"

    def __init__(self, path: Path) -> None:
        self.path = path
        self.files = [path]
        if not path.is_file():
            raise InputError(path, "no such file" if not path.exists() else "not a file")
        self.size = path.stat().st_size
        if self.size == 0:
            raise InputError(path, "empty file (0 bytes), not an MCAP")
        self._stores: dict[int, Any] = {}
        with open(path, "rb") as stream:
            head = stream.read(len(MCAP_MAGIC))
            stream.seek(max(0, self.size - len(MCAP_MAGIC)))
            tail = stream.read()
        if head != MCAP_MAGIC:
            raise InputError(path, "not an MCAP file (it does not start with the MCAP magic bytes)")
        if tail != MCAP_MAGIC or self.size < 2 * len(MCAP_MAGIC) + 1:
            raise InputError(path, "truncated MCAP (no footer: the recording did not finish, or the file was cut; "
                                   "`mcap recover` may rescue the messages before the cut)")
        with rephrased(path, "corrupt MCAP"):
            with open(path, "rb") as stream:
                reader = self._reader(stream)
                self.profile = reader.get_header().profile
                summary = reader.get_summary()
                self.summary = summary if summary is not None and summary.chunk_indexes else None
                if summary is None:  # unindexed: one scan of the records
                    schemas, channels, counts = self._scan(stream)
                else:
                    schemas, channels = dict(summary.schemas), dict(summary.channels)
                    counts = dict(summary.statistics.channel_message_counts) if summary.statistics else None
        self.schemas, self.channels = schemas, channels
        self.topics = self._topics(counts)

    def _reader(self, stream: Any) -> Any:
        from mcap.reader import SeekingReader

        return SeekingReader(stream, validate_crcs=True, record_size_limit=self.size)

    def _scan(self, stream: Any) -> tuple[dict, dict, dict]:
        from mcap.records import Channel, Message, Schema
        from mcap.stream_reader import StreamReader

        stream.seek(0)
        schemas, channels, counts = {}, {}, Counter()
        for record in StreamReader(stream, validate_crcs=True, record_size_limit=self.size).records:
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                counts[record.channel_id] += 1
        return schemas, channels, dict(counts)

    def _topics(self, counts: dict[int, int] | None) -> dict[str, TopicInfo]:
        by_topic: dict[str, list] = {}
        for channel in self.channels.values():
            by_topic.setdefault(channel.topic, []).append(channel)
        topics = {}
        for name, channels in sorted(by_topic.items()):
            types = {normalise_msgtype(self.schemas[c.schema_id].name) if c.schema_id in self.schemas else "" for c in channels}
            encodings = {c.message_encoding for c in channels}
            count = None if counts is None else sum(counts.get(c.id, 0) for c in channels)
            msgtype = types.pop() if len(types) == 1 else None
            topics[name] = TopicInfo(name, msgtype or None, count, encodings.pop() if len(encodings) == 1 else "mixed")
        return topics

    def _store(self, channel: Any, schema: Any) -> Any:
        key = channel.schema_id
        if key in self._stores:
            return self._stores[key]
        from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

        if schema is None or not schema.data or schema.encoding == "":
            store = _ros1_default_store() if channel.message_encoding == "ros1" else _ros2_default_store()
        else:
            text = schema.data.decode()
            store = get_typestore(Stores.EMPTY)
            if schema.encoding in ("ros2msg", "ros1msg"):
                store.register(get_types_from_msg(text, normalise_msgtype(schema.name)))
            elif schema.encoding in ("ros2idl", "omgidl"):
                sep = "=" * 80 + "\n"
                parts = [p.split("\n", 1)[1] for p in text.split(sep)[1:]] if text.startswith(f"{sep}IDL: ") else [text]
                for idl in parts:
                    store.register(get_types_from_idl(idl))
            else:
                raise ValueError(f"unknown schema encoding '{schema.encoding}'")
        self._stores[key] = store
        return store

    def _deserializer(self, schema: Any, channel: Any, data: bytes) -> Callable[[], Any]:
        def run() -> Any:
            encoding = channel.message_encoding
            if encoding not in SUPPORTED_ENCODINGS:
                raise ValueError(f"unknown message encoding '{encoding}' (readable: {', '.join(SUPPORTED_ENCODINGS)})")
            if schema is None:
                raise ValueError("the channel has no schema")
            store = self._store(channel, schema)
            typename = normalise_msgtype(schema.name)
            return store.deserialize_ros1(data, typename) if encoding == "ros1" else store.deserialize_cdr(data, typename)

        return run

    HEAD_BYTES = 4096  # enough for a PointCloud2 head with dozens of fields

    def heads(self, topics: Sequence[str], cloud_topic: str) -> list[RawMessage] | None:
        """The index pass's messages: the cloud topic's as heads (parsed without decompressing
        their points), the others whole; None when the file has no chunk index, when a head does
        not parse, or when the first head disagrees with the deserialised first cloud (a
        non-standard definition): the caller then reads every message whole."""
        if self.summary is None:
            return None
        ids = {cid: (self.HEAD_BYTES if c.topic == cloud_topic else None) for cid, c in self.channels.items() if c.topic in topics}
        out: list[RawMessage] = []
        with rephrased(self.path, "corrupt or truncated MCAP"), open(self.path, "rb") as stream:
            try:
                for item in iter_heads(stream, self.summary, ids):
                    channel = self.channels[item.channel_id]
                    head = None
                    if ids[item.channel_id] is not None:
                        if channel.message_encoding not in SUPPORTED_ENCODINGS:
                            return None
                        head = parse_cloud_head(item.data, channel.message_encoding)
                    schema = self.schemas.get(channel.schema_id)
                    deserialize = self._deserializer(schema, channel, item.data) if item.complete else _no_body
                    out.append(RawMessage(channel.topic, item.log_time, self.path, deserialize, head))
            except HeadError:
                return None
        first = next((m for m in out if m.topic == cloud_topic), None)
        if first is not None and not self._head_matches(first, cloud_topic):
            return None
        return out

    def _head_matches(self, first: RawMessage, cloud_topic: str) -> bool:
        with closing(self.messages([cloud_topic])) as messages:
            whole = next(messages, None)
            try:
                return whole is not None and CloudHead.of(whole.deserialize()) == first.head
            except Exception:  # noqa: BLE001 - a message that does not deserialise: the full pass reports it
                return False

    def messages(self, topics: Sequence[str]) -> Iterator[RawMessage]:
        """The messages of ``topics`` in log-time order. An indexed file whose chunks follow one
        another in time is read chunk by chunk, the next chunk read and decompressed in a
        thread while this one is decoded; any other file through the mcap reader."""
        if not topics:
            return
        ids = {cid for cid, c in self.channels.items() if c.topic in topics}
        chunks = None if self.summary is None else chunks_in_time_order(self.summary, ids)
        if chunks is not None:
            yield from self._chunked_messages(chunks, ids)
            return
        with rephrased(self.path, "corrupt or truncated MCAP"):
            stream = open(self.path, "rb")
        try:
            with rephrased(self.path, "corrupt or truncated MCAP"):
                records = self._reader(stream).iter_messages(topics=list(topics), log_time_order=True)
            while True:
                with rephrased(self.path, "corrupt or truncated MCAP"):
                    try:
                        schema, channel, message = next(records)
                    except StopIteration:
                        return
                yield RawMessage(channel.topic, message.log_time, self.path, self._deserializer(schema, channel, message.data))
        finally:
            stream.close()

    def _chunked_messages(self, chunks: list[Any], ids: set[int]) -> Iterator[RawMessage]:
        with rephrased(self.path, "corrupt or truncated MCAP"):
            stream = open(self.path, "rb")

        def decompressed() -> Iterator[bytes]:
            for chunk in chunks:
                with rephrased(self.path, "corrupt or truncated MCAP"):
                    yield read_chunk(stream, chunk)

        records_ahead = prefetch(decompressed(), depth=2)
        try:
            for records in records_ahead:
                with rephrased(self.path, "corrupt or truncated MCAP"):
                    found = chunk_messages(records, ids)
                for log_time, channel_id, payload in found:
                    channel = self.channels[channel_id]
                    schema = self.schemas.get(channel.schema_id)
                    yield RawMessage(channel.topic, log_time, self.path, self._deserializer(schema, channel, payload))
        finally:
            records_ahead.close()
            stream.close()


def _no_body() -> Any:
    raise ValueError("only the head of this message was read")


class RosbagsLog:
    """ROS 1 bags (one or several) or one ROS 2 bag folder, through rosbags' AnyReader."""

    def __init__(self, paths: list[Path], kind: str, label: Path, files: list[Path]) -> None:
        self.paths = paths
        self.kind = kind
        self.path = label
        self.files = files  # what the fingerprint covers
        with self._open() as reader:
            self.topics = self._topics(reader)

    @contextmanager
    def _open(self) -> Iterator[Any]:
        from rosbags.highlevel import AnyReader

        with rephrased(self.path, f"cannot read this {self.kind} (corrupt or truncated?)"):
            reader = AnyReader(self.paths, default_typestore=None if self.kind.startswith("ROS 1") else _ros2_default_store())
            reader.open()
        try:
            yield reader
        finally:
            try:
                reader.close()
            except Exception:  # noqa: BLE001 - closing a broken reader must not hide the real error
                pass

    def _topics(self, reader: Any) -> dict[str, TopicInfo]:
        topics = {}
        for name, info in sorted(reader.topics.items()):
            encodings = {getattr(c.ext, "serialization_format", "ros1") for c in info.connections}
            msgtype = normalise_msgtype(info.msgtype) if info.msgtype else None
            topics[name] = TopicInfo(name, msgtype, info.msgcount, encodings.pop() if len(encodings) == 1 else "mixed")
        return topics

    def messages(self, topics: Sequence[str]) -> Iterator[RawMessage]:
        with self._open() as reader:
            connections = [c for c in reader.connections if c.topic in topics]
            if not connections:
                return
            with rephrased(self.path, f"corrupt or truncated {self.kind}"):
                records = reader.messages(connections=connections)
            while True:
                with rephrased(self.path, f"corrupt or truncated {self.kind}"):
                    try:
                        connection, log_ns, raw = next(records)
                    except StopIteration:
                        return
                file = Path(getattr(connection.owner, "path", self.path))
                yield RawMessage(connection.topic, log_ns, file, self._deserializer(reader, connection, raw))

    @staticmethod
    def _deserializer(reader: Any, connection: Any, raw: bytes) -> Callable[[], Any]:
        def run() -> Any:
            encoding = getattr(connection.ext, "serialization_format", "ros1")
            if encoding not in SUPPORTED_ENCODINGS:
                raise ValueError(f"unknown message encoding '{encoding}' (readable: {', '.join(SUPPORTED_ENCODINGS)})")
            return reader.deserialize(raw, connection.msgtype)

        return run
