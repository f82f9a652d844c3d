"""Issue 17, item 4 (part): a plain folder of scans in (``folder:PATH``): .bin, .pcd and .ply files (the latter two
written and read by Open3D), stamps from timestamps.txt; bad files in one line (tests/service/test_folder_ingest.py
streams one through a real server)."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from helpers import write_scan_folder
from urbansg.sources.base import DatasetError
from urbansg.sources.spec import open_dataset

pytest.importorskip("open3d", reason="Open3D is installed by make setup (the [sim] extra)")


@pytest.fixture
def scan_folder(tmp_path):
    return write_scan_folder(tmp_path / "drive")


def test_every_format_reads_back_its_points_and_stamp(scan_folder):
    folder, scans, stamps = scan_folder
    source = open_dataset(f"folder:{folder}")
    frames = list(source)
    assert len(source) == len(frames) == 6
    for frame, scan, stamp in zip(frames, scans, stamps):
        np.testing.assert_array_equal(frame.points, scan)  # float32 in, float32 out, in every format
        assert frame.stamp == stamp and frame.gt_T_world_lidar is None and frame.cameras == ()


@pytest.mark.parametrize("damage, message", [
    ("truncated", "not a whole number"), ("stamps", "5 stamps for 6 scans"), ("order", "stamps must increase"),
    ("empty", "no scans")])
def test_bad_folders_are_one_line_naming_the_file(scan_folder, damage, message):
    folder, _, stamps = scan_folder
    if damage == "truncated":
        (folder / "000000.bin").write_bytes(np.zeros(10, np.float32).tobytes()[:-4])
    elif damage == "stamps":
        (folder / "timestamps.txt").write_text("".join(f"{float(t)!r}\n" for t in stamps[:5]))
    elif damage == "order":
        (folder / "timestamps.txt").write_text("".join(f"{float(t)!r}\n" for t in stamps[::-1]))
    else:
        for p in folder.iterdir():
            p.unlink()
    with pytest.raises(DatasetError, match=message):
        list(open_dataset(f"folder:{folder}"))
    done = subprocess.run([sys.executable, "-m", "urbansg.cli", "agent", "--agent-id", "a1", "--dry-run",
                           "--no-progress", "--dataset", f"folder:{folder}"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode != 0 and "Traceback" not in done.stderr and message in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
