"""Issue 17, item 6 (part): the wire contract passes buf lint (STANDARD; the exceptions are comment ignores on names
released in urbansg.v1), and buf breaking finds nothing against the released contract (proto/releases/)."""
from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BUF = REPO / ".tools" / "node_modules" / ".bin" / "buf"


@pytest.fixture(scope="module")
def buf() -> Path:
    if not BUF.exists():
        message = f"buf is not installed at {BUF}: `make test` installs it (npm install --prefix .tools @bufbuild/buf)"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    return BUF


def _run(buf: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(buf), *args], cwd=REPO, capture_output=True, text=True, timeout=120)


def test_buf_lint_passes(buf):
    done = _run(buf, "lint")
    assert done.returncode == 0, done.stdout + done.stderr


def test_nothing_breaks_the_released_contract(buf):
    done = _run(buf, "breaking", "--against", "proto/releases/urbansg-v1.json")
    assert done.returncode == 0, done.stdout + done.stderr


def test_buf_breaking_catches_a_renamed_field(buf, tmp_path):
    """The check can fail: a copy of the contract with a field renumbered is reported against the release."""
    import shutil

    copy = tmp_path / "proto"
    shutil.copytree(REPO / "proto", copy)
    query = copy / "urbansg" / "v1" / "query.proto"
    query.write_text(query.read_text().replace("uint32 limit = 13;", "uint32 limit = 99;"))
    (tmp_path / "buf.yaml").write_text((REPO / "buf.yaml").read_text())
    done = subprocess.run([str(buf), "breaking", "--against", str(REPO / "proto" / "releases" / "urbansg-v1.json")],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode != 0 and "limit" in done.stdout
