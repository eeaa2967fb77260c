from __future__ import annotations

import pytest

from inaf_batch.engine.config import build_section, load_pipeline, parse_override, stable_hash
from inaf_batch.errors import ConfigError
from inaf_batch.stages.ingest import IngestConfig
from inaf_batch.stages.metrics import MetricsConfig


def test_override_values_are_read_as_toml():
    assert parse_override("icp_qe.voxel_size=0.5") == ("icp_qe", "voxel_size", 0.5)
    assert parse_override("odometry.head=icp") == ("odometry", "head", "icp")
    assert parse_override("a.flag=true") == ("a", "flag", True)
    with pytest.raises(ConfigError, match="section.key=value"):
        parse_override("novalue")


def test_section_rejects_unknown_keys_and_wrong_types():
    assert build_section("ingest", IngestConfig, {"row_group_scans": 4}).row_group_scans == 4
    with pytest.raises(ConfigError, match="unknown key ingest.row_groups"):
        build_section("ingest", IngestConfig, {"row_groups": 4})
    with pytest.raises(ConfigError, match="must be int"):
        build_section("ingest", IngestConfig, {"row_group_scans": "four"})
    with pytest.raises(ConfigError, match="at least 1"):
        build_section("metrics", MetricsConfig, {"rpe_delta": 0})


def test_stable_hash_is_canonical():
    a = build_section("ingest", IngestConfig, {"row_group_scans": 4})
    assert stable_hash({"x": a, "y": 1}) == stable_hash({"y": 1, "x": IngestConfig(row_group_scans=4)})
    assert stable_hash(a) != stable_hash(IngestConfig(row_group_scans=5))


def test_shipped_pipeline_loads():
    pipeline = load_pipeline("icp")
    assert pipeline.stages == ("ingest", "icp_qe", "odometry", "metrics")
    with pytest.raises(ConfigError, match="no such pipeline"):
        load_pipeline("nonexistent")


def test_loop_closure_variant_adds_or_removes_the_backend_stages():
    from inaf_batch.engine.config import load_pipeline, with_loop_closure

    icp = load_pipeline("icp")
    closed = with_loop_closure(icp, True)
    assert closed.stages == ("ingest", "icp_qe", "odometry", "loops", "backend", "metrics") and closed.name == "icp_lc"
    assert with_loop_closure(closed, False).stages == icp.stages and with_loop_closure(closed, False).name == "icp"
    full = load_pipeline("icp_lc")
    assert with_loop_closure(full, False).stages == icp.stages
    assert with_loop_closure(icp, False) == icp
