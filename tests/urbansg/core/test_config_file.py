"""One configuration: sections for every component, a TOML file (--config / URBANSG_CONFIG) under URBANSG_*
variables under command-line options, the whole of it printed, the defaults printed, and what a hosted worker gets."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from urbansg.core.config import Settings, default_settings, load_settings
from urbansg.core.errors import ConfigError

REPO = Path(__file__).resolve().parents[3]
FILE = """
db = "duckdb:///from-file.duckdb"
[serve]
roles = ["ingest", "query", "scenegraph"]
[slam]
sc_threshold = 0.3
batch_keyframes = 8
[scenegraph.fusion]
min_keyframes = 4
link_distance_m = [["tree", 1.5]]
[agent.odometry]
num_threads = 2
"""


@pytest.fixture
def config_file(tmp_path, monkeypatch):
    path = tmp_path / "urbansg.toml"
    path.write_text(FILE)
    monkeypatch.setenv("URBANSG_CONFIG", str(path))
    for name in [n for n in os.environ if n.startswith("URBANSG_") and n not in ("URBANSG_CONFIG", "URBANSG_DATA")]:
        monkeypatch.delenv(name)
    return path


def test_the_file_sets_every_section_and_the_environment_and_options_win(config_file, monkeypatch):
    s = load_settings()
    assert (s.db, s.serve.roles, s.slam.sc_threshold, s.agent.odometry.num_threads) == \
        ("duckdb:///from-file.duckdb", ("ingest", "query", "scenegraph"), 0.3, 2)
    assert s.scenegraph.fusion.min_keyframes == 4 and s.scenegraph.fusion.link_distance("tree") == 1.5
    assert s.scenegraph.fusion.link_distance("pole") == 0.0  # a table given in the file replaces the default one
    monkeypatch.setenv("URBANSG_SLAM__SC_THRESHOLD", "0.25")
    monkeypatch.setenv("URBANSG_SCENEGRAPH__FUSION__MIN_KEYFRAMES", "3")
    monkeypatch.setenv("URBANSG_SERVE__ROLES", "ingest,slam")
    assert load_settings().serve.roles == ("ingest", "slam")  # the variable, comma-separated, beats the file
    s = load_settings(db="duckdb:///option.duckdb", serve={"roles": "query"})
    assert (s.slam.sc_threshold, s.scenegraph.fusion.min_keyframes, s.db, s.serve.roles, s.slam.batch_keyframes) == \
        (0.25, 3, "duckdb:///option.duckdb", ("query",), 8)
    hash(s.scenegraph)  # still frozen dataclasses: the algorithms hash them


@pytest.mark.parametrize("text, named", [("[slam]\nsc_treshold = 0.3\n", "slam.sc_treshold"),
                                         ("[scenegraph.fusion]\nmin_keyframe = 3\n", "scenegraph.fusion.min_keyframe"),
                                         ("[slam]\nsc_threshold = 'low'\n", "URBANSG_SLAM__SC_THRESHOLD"),
                                         ("[slam\n", "not valid TOML")])
def test_a_bad_file_is_a_config_error_naming_the_setting(tmp_path, monkeypatch, text, named):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    monkeypatch.setenv("URBANSG_CONFIG", str(path))
    with pytest.raises(ConfigError, match=named.replace(".", r"\.")):
        load_settings()


def test_the_defaults_ignore_file_and_environment(config_file, monkeypatch):
    monkeypatch.setenv("URBANSG_SLAM__SC_THRESHOLD", "0.25")
    defaults = default_settings().model_dump()
    assert load_settings().slam.sc_threshold == 0.25 and defaults["slam"]["sc_threshold"] == 0.35
    monkeypatch.delenv("URBANSG_CONFIG")
    monkeypatch.delenv("URBANSG_SLAM__SC_THRESHOLD")
    monkeypatch.delenv("URBANSG_DATA", raising=False)
    assert defaults == Settings().model_dump()  # what reading no file and no variable gives


def _cli(*args, env=None):
    return subprocess.run([sys.executable, "-m", "urbansg.cli", *args], capture_output=True, text=True, timeout=60,
                          cwd=REPO, env={**{k: v for k, v in os.environ.items() if k != "URBANSG_CONFIG"}, **(env or {})})


def test_the_command_prints_the_whole_configuration_from_a_file(tmp_path):
    path = tmp_path / "urbansg.toml"
    path.write_text(FILE)
    done = _cli("--config", str(path), "config", env={"URBANSG_AGENT__KEYFRAMES__DISTANCE_M": "6.5"})
    assert done.returncode == 0, done.stderr
    printed = json.loads(done.stdout)
    assert set(printed) >= {"serve", "ingest", "query", "store", "agent", "slam", "scenegraph"}
    assert printed["slam"]["sc_threshold"] == 0.3 and printed["agent"]["keyframes"]["distance_m"] == 6.5
    assert printed["scenegraph"]["fusion"]["min_keyframes"] == 4
    defaults = json.loads(_cli("--config", str(path), "config", "--defaults").stdout)
    assert defaults["slam"]["sc_threshold"] == 0.35 and defaults["scenegraph"]["fusion"]["min_keyframes"] == 2
    missing = _cli("--config", str(tmp_path / "none.toml"), "config")
    assert missing.returncode == 2 and "none.toml" in missing.stderr and "Traceback" not in missing.stderr


def test_hosted_workers_run_with_the_servers_sections(config_file, duckdb_url):
    from graph_store import open_store
    from graph_store.migrate import upgrade_to_head
    from urbansg.workers import scene_graph_builder, slam_worker

    upgrade_to_head(duckdb_url)
    settings = load_settings()
    with open_store(duckdb_url) as store:
        runner = slam_worker(store, threading.Event(), settings).make_runner(store)
        assert runner.__self__.config == settings.slam and runner.__self__.config.sc_threshold == 0.3
        builder = scene_graph_builder(store, threading.Event(), settings)
        assert builder.cli_args == ["scenegraph"]  # a child process reads the same file: URBANSG_CONFIG is inherited
