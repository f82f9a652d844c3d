"""How a run shows its progress: a rich bar on stderr for a person, and a JSON status file for a program (the demo
reads it instead of parsing the bar)."""
from __future__ import annotations

import json
import os
import time
from pathlib import Path


class RunProgress:
    """``update(summary)`` after every frame; ``close(summary)`` at the end (the status file then says done)."""

    def __init__(self, total: int, name: str, show: bool = False, status_file: str | Path | None = None,
                 every_s: float = 0.5):
        self.total, self.every_s = total, every_s
        self.status_file = Path(status_file) if status_file else None
        self._written = -1e9
        self._bar = self._task = None
        if show:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self._bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TimeRemainingColumn(), TextColumn("{task.fields[counts]}"),
                                 console=Console(stderr=True))
            self._bar.start()
            self._task = self._bar.add_task(name, total=total, counts="")

    def update(self, summary) -> None:
        if self._bar is not None:
            self._show(summary)
        if self.status_file is not None and time.monotonic() - self._written >= self.every_s:
            self._write(summary, done=False)

    def close(self, summary) -> None:
        if self._bar is not None:
            self._show(summary)
            self._bar.stop()
        if self.status_file is not None:
            self._write(summary, done=True)

    def _show(self, summary) -> None:
        self._bar.update(self._task, completed=summary.frames,
                         counts=f"kf {summary.keyframes}  fail {summary.odometry_failures}  "
                                f"static {summary.static_observations}  dyn {summary.dynamic_observations}")

    def _write(self, summary, done: bool) -> None:
        self._written = time.monotonic()
        status = {"frames": summary.frames, "total": self.total, "keyframes": summary.keyframes,
                  "odometry_failures": summary.odometry_failures, "done": done}
        tmp = self.status_file.with_name(self.status_file.name + ".tmp")
        tmp.write_text(json.dumps(status))
        os.replace(tmp, self.status_file)  # a reader never sees half a file


def read_status(path: str | Path) -> dict | None:
    """A run's last status, or None before its first write."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
