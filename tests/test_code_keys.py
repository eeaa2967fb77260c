"""Cache keys follow the code: an edited algorithm function re-keys the stage that calls it and the
stages after it, and nothing before; a comment does not. Measured on a copy of the package with one
function edited, planned by the real CLI in a process of its own."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from tests.test_wheel import run_cli_from

PACKAGE = Path(__file__).resolve().parent.parent / "inaf_batch"
PIPELINE = "icp_lc"  # ingest, icp_qe, odometry, loops, backend, map_scans, map, metrics


def _copy_package(where: Path) -> Path:
    shutil.copytree(PACKAGE, where / "inaf_batch", ignore=shutil.ignore_patterns("__pycache__", "weights"))
    (where / "inaf_batch" / "weights").symlink_to(PACKAGE / "weights")
    return where


def _keys(site: Path, root: Path, cwd: Path) -> dict[str, str]:
    done = run_cli_from(site, cwd, "stages", "--pipeline", PIPELINE, "--input", str(root), "--sequence", "00", "--cache-dir", str(cwd / "cache"))
    assert done.returncode == 0, done.stderr
    rows = re.findall(r"^\s+(\w+)\s+v\d+\s+([0-9a-f]{32})", done.stdout, flags=re.M)
    assert len(rows) == 8, done.stdout
    return dict(rows)


def _edit_function(path: Path, name: str, line: str) -> None:
    """Put `line` first in the body of function `name` (after its possibly multi-line signature)."""
    lines = path.read_text().splitlines(keepends=True)
    start = next(i for i, text in enumerate(lines) if re.match(rf"\s*def {name}\(", text))
    end = next(i for i in range(start, len(lines)) if lines[i].rstrip().endswith(":"))
    indent = re.match(r"\s*", lines[start]).group(0) + "    "
    lines.insert(end + 1, f"{indent}{line}\n")
    path.write_text("".join(lines))


def _changed(before: dict[str, str], after: dict[str, str]) -> set[str]:
    return {name for name in before if before[name] != after[name]}


@pytest.fixture
def package_copy(tmp_path, kitti_copy):
    site = _copy_package(tmp_path / "site")
    cwd = tmp_path / "work"
    cwd.mkdir()
    return site, kitti_copy(3), cwd


@pytest.mark.parametrize(
    "module, function, recomputed",
    [
        ("backend/pose_graph.py", "_sigmas", {"backend", "map", "metrics"}),
        ("backend/scan_context.py", "ring_key", {"loops", "backend", "map", "metrics"}),
        ("registration/icp.py", "kernel_weights", {"icp_qe", "odometry", "loops", "backend", "map_scans", "map", "metrics"}),
        ("evaluation/kitti_metric.py", "kitti_errors", {"metrics"}),
        ("backend/edges.py", "chosen_loops", {"loops", "backend", "map", "metrics"}),  # loops reads its drift gate
        # the engine's table readers compute what goes into entries: unlike its plumbing, they are keyed
        ("engine/readers.py", "ground_truth", {"metrics"}),
    ],
)
def test_an_edited_function_rekeys_its_stage_and_what_follows(package_copy, module, function, recomputed):
    site, root, cwd = package_copy
    before = _keys(site, root, cwd)
    _edit_function(site / "inaf_batch" / module, function, "edited = 1  # a real statement")
    assert _changed(before, _keys(site, root, cwd)) == recomputed


def test_a_comment_or_the_engine_changes_no_key(package_copy):
    site, root, cwd = package_copy
    before = _keys(site, root, cwd)
    _edit_function(site / "inaf_batch" / "backend" / "pose_graph.py", "_sigmas", "# only a comment")
    _edit_function(site / "inaf_batch" / "engine" / "cache.py", "file_sha256", "edited = 1")  # the engine moves data
    assert _keys(site, root, cwd) == before


def _forget_digests(monkeypatch) -> None:
    """This process's digests and imports forgotten, as in a new process."""
    from inaf_batch.engine import code_digest

    monkeypatch.setattr(code_digest, "_MEMO", {})
    for cached in (code_digest._imports_of, code_digest._file_digest, code_digest._bytes_digest):
        cached.cache_clear()


def test_the_digests_are_remembered_beside_the_cache_and_an_unreadable_memo_is_recomputed(tmp_path, monkeypatch):
    from inaf_batch.engine import code_digest

    roots = ("inaf_batch.stages.icp_qe",)
    memo = tmp_path / "cache" / "code-digests.json"
    _forget_digests(monkeypatch)
    with code_digest.remembered_in(memo):
        computed = code_digest.code_digest(roots)
    saved = json.loads(memo.read_text())
    assert any(key.startswith("imports:inaf_batch.registration.icp:") for key in saved)

    _forget_digests(monkeypatch)

    def no_parsing(*args):
        raise AssertionError("parsed again though the memo has it")

    with monkeypatch.context() as patched:
        patched.setattr(code_digest, "_parse_imports", no_parsing)
        patched.setattr(code_digest, "_token_digest", no_parsing)
        with code_digest.remembered_in(memo):
            assert code_digest.code_digest(roots) == computed

    memo.write_text('{"tokens": ')  # cut short, as by a full disk
    _forget_digests(monkeypatch)
    with code_digest.remembered_in(memo):
        assert code_digest.code_digest(roots) == computed
    assert json.loads(memo.read_text()) == saved
