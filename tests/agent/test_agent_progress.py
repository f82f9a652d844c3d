"""The run's progress for programs: a JSON status file, always whole, that says done at the end."""
from __future__ import annotations

from agent.progress import RunProgress, read_status
from agent.runner import RunSummary


def test_the_status_file_follows_the_run_and_says_done(tmp_path):
    path = tmp_path / "a.status.json"
    assert read_status(path) is None
    shown = RunProgress(total=5, name="a", status_file=path, every_s=0.0)
    summary = RunSummary()
    for i in range(3):
        summary.frames, summary.keyframes = i + 1, i // 2
        shown.update(summary)
        assert read_status(path) == {"frames": i + 1, "total": 5, "keyframes": i // 2, "odometry_failures": 0,
                                     "done": False}
    shown.close(summary)
    assert read_status(path)["done"] is True and not list(tmp_path.glob("*.tmp"))


def test_the_bar_goes_to_stderr(capsys):
    shown = RunProgress(total=2, name="a", show=True)
    summary = RunSummary(frames=2, keyframes=1)
    shown.update(summary)
    shown.close(summary)
    captured = capsys.readouterr()
    assert captured.out == "" and "kf 1" in captured.err
