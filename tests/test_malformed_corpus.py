"""Every case of the malformed-input corpus (``tests/corpus/cases.toml``) through ``inaf-batch run``:
exit 2, one line on stderr naming the file and the problem, no traceback, nothing written under
--out, no cache entry (whole or partial), and nothing written anywhere else.

Most cases run in-process through click's runner (the package is imported once); the cases
marked ``subprocess`` run the installed console script, which is what a user sees."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
import warnings
from pathlib import Path

import pytest
from click.testing import CliRunner

from inaf_batch.engine.cache import CacheStore
from inaf_batch.cli import main

CORPUS = Path(__file__).parent / "corpus"
CASES = tomllib.loads((CORPUS / "cases.toml").read_text())["case"]
BIN = Path(sys.executable).parent / "inaf-batch"


def _tree(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*"))}


CORPUS_BEFORE = _tree(CORPUS)


def _run(case: dict, cwd: Path) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of the case run from `cwd`, with --out and the cache inside it."""
    args = ["run", "--input", str(CORPUS / case["input"]), *case.get("args", []), "--out", "out", "--cache-dir", "cache"]
    if case.get("subprocess"):
        command = [str(BIN)] if BIN.exists() else [sys.executable, "-m", "inaf_batch.cli"]
        env = {k: v for k, v in os.environ.items() if k != "INAF_DEBUG"}
        done = subprocess.run([*command, *args], capture_output=True, text=True, cwd=cwd, timeout=120, env=env)
        return done.returncode, done.stdout, done.stderr
    previous = Path.cwd()
    os.chdir(cwd)
    try:
        # pytest keeps warnings off stderr; a real run would print them, so none may be raised
        with warnings.catch_warnings(record=True) as raised:
            warnings.simplefilter("always")
            result = CliRunner().invoke(main, args, env={"INAF_DEBUG": None})
    finally:
        os.chdir(previous)
    assert not raised, [str(w.message) for w in raised]
    # Anything but the SystemExit of friendly_errors is an exception that escaped the CLI.
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    return result.exit_code, result.stdout, result.stderr


@pytest.mark.parametrize("case", CASES, ids=[c["name"] for c in CASES])
def test_corpus_case(case, tmp_path):
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    code, stdout, stderr = _run(case, cwd)
    lines = stderr.splitlines()
    assert code == 2, (code, stderr)
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr and stdout == ""
    named = str(CORPUS / case.get("names", case["input"]))
    assert lines[0].startswith(f"inaf-batch: error: {named}:"), lines[0]
    assert case["error"] in lines[0], lines[0]
    # Nothing under --out, no cache entry and no leftover, nothing else in the working folder.
    out, cache = cwd / "out", cwd / "cache"
    assert not out.exists() or not any(out.iterdir())
    store = CacheStore(cache)
    assert list(store.entries()) == [] and list(store.leftovers()) == []
    assert {p.name for p in cwd.iterdir()} <= {"out", "cache"}


def test_every_corpus_entry_is_a_case():
    """The corpus is the catalogue: no file in it that no case reads, no case without its file."""
    inputs = {c["input"] for c in CASES}
    entries = {f"{group}/{p.name}" for group in ("kitti", "logs", "folders") for p in (CORPUS / group).iterdir()}
    assert entries == inputs


def test_the_corpus_is_left_as_it_was():
    """Reading a broken input writes nothing beside it (runs after the cases in file order)."""
    assert _tree(CORPUS) == CORPUS_BEFORE
