"""Issue 17, item 4 (part): a folder of .bin / .pcd / .ply scans streamed by the agent through a real server."""
from __future__ import annotations

import pytest

from helpers import TOKENS, write_scan_folder

pytest.importorskip("open3d", reason="Open3D is installed by make setup (the [sim] extra)")


def test_a_folder_streams_through_a_real_server(tmp_path, start_server):
    from agent.service import stream_agent

    folder, scans, _ = write_scan_folder(tmp_path / "drive")
    srv, address = start_server()
    report = stream_agent(address, "a1", TOKENS["a1"], f"folder:{folder}", time_offset_s=0.0)
    assert report.flushed and report.client.rejected == [] and report.summary.frames == len(scans)
    assert srv.store.keyframe_counts()["a1"] == report.summary.keyframes >= 1
