"""The MCAP index pass that reads only cloud heads: the same index as reading every message
whole, whatever the chunk compression and size, and a fallback where heads cannot be used."""

from __future__ import annotations

import numpy as np
import pytest

from inaf_batch.io.ros_logs import write_mcap
from inaf_batch.sources.mcap_heads import CloudHead, HeadError, parse_cloud_head
from inaf_batch.sources.rosbag import McapSource
from tests.test_ros_sources import PC2, check_source, drive  # noqa: F401 - the fixture


def whole_index(path):
    """The index as the full pass makes it (the heads path switched off)."""
    source = McapSource(path)
    source.log.summary = None
    return source._index


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
@pytest.mark.parametrize("chunk_size", [1 << 10, 64 << 20])  # a cloud per chunk; everything in one chunk
def test_heads_index_equals_the_whole_pass(tmp_path, drive, compression, chunk_size):
    path = tmp_path / "drive.mcap"
    write_mcap(drive, path, compression=compression, chunk_size=chunk_size)
    source = McapSource(path)
    heads = source.log.heads([source.topic, "/ground_truth/pose"], source.topic)
    assert heads is not None and all(m.head is not None for m in heads if m.topic == source.topic)
    fast, slow = source._index, whole_index(path)
    np.testing.assert_array_equal(fast.stamps_ns, slow.stamps_ns)
    np.testing.assert_array_equal(fast.rank, slow.rank)
    assert (fast.frame_id, fast.gt_topic, fast.stamp_source) == (slow.frame_id, slow.gt_topic, slow.stamp_source)
    np.testing.assert_allclose(source.gt_poses, McapSource(path).gt_poses)
    check_source(source, drive, point_time=True)


def test_a_cloud_head_parses_like_the_deserialised_message(tmp_path, drive):
    path = tmp_path / "drive.mcap"
    write_mcap(drive, path)
    source = McapSource(path)
    whole = next(source.log.messages([source.topic]))
    data = whole.deserialize()
    from mcap.reader import make_reader

    with open(path, "rb") as stream:
        _, channel, message = next(make_reader(stream).iter_messages(topics=[source.topic]))
    head = parse_cloud_head(message.data[:4096], channel.message_encoding)
    assert head == CloudHead.of(data)
    assert head.data_length == len(data.data) and head.width * head.point_step == head.data_length


def test_a_short_or_foreign_payload_is_a_head_error():
    with pytest.raises(HeadError):
        parse_cloud_head(b"\x00\x01\x00\x00" + b"\x01" * 10, "cdr")
    with pytest.raises(HeadError):
        parse_cloud_head(b"\x00\x03\x00\x00" + b"\x00" * 64, "cdr")  # PL_CDR, not plain CDR
