"""Configuration from URBANSG_* variables, token parsing, and the insecure-mode guard."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from ingest.auth import TokenRegistry, bearer_token, require_safe_binding
from urbansg.server import authenticator_for
from urbansg.core.config import Settings, load_settings
from urbansg.core.errors import UrbansgError


def test_env_prefix_and_nested_sections(monkeypatch):
    monkeypatch.setenv("URBANSG_DB", "postgresql://x@127.0.0.1/db")
    monkeypatch.setenv("URBANSG_INGEST__MAX_POINTS", "1234")
    settings = load_settings(listen="127.0.0.1:9")
    assert settings.db == "postgresql://x@127.0.0.1/db"
    assert settings.ingest.max_points == 1234 and settings.listen == "127.0.0.1:9"


def test_config_command_prints_effective_config_with_secrets_masked():
    env = {"URBANSG_TOKENS": "a1=supersecret", "URBANSG_INGEST__SERVER_DEADLINE_S": "3.5", "PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-m", "urbansg.cli", "config"], capture_output=True, text=True,
                         env=env, timeout=60)
    assert out.returncode == 0, out.stderr
    config = json.loads(out.stdout)
    assert config["ingest"]["server_deadline_s"] == 3.5 and config["tokens"] == "***"
    assert "supersecret" not in out.stdout


def test_inline_and_file_tokens(tmp_path):
    file = tmp_path / "tokens.json"
    file.write_text(json.dumps({"tokens": [{"token": "t3", "agent_id": "a3"},
                                           {"token": "t9", "name": "analyst", "scopes": ["read"]}]}))
    registry = TokenRegistry.from_settings(Settings(tokens="a1=t1,*viewer=t2", tokens_file=file))
    assert registry.lookup("t1").agent_id == "a1" and registry.lookup("t1").may_write_as("a1")
    assert not registry.lookup("t1").may_write_as("a2")
    assert registry.lookup("t2").agent_id is None and "ingest" not in registry.lookup("t2").scopes
    assert registry.lookup("t3").may_write_as("a3")
    assert registry.lookup("t9").scopes == frozenset({"read"})
    assert registry.lookup("nope") is None


def test_malformed_tokens_are_reported():
    with pytest.raises(UrbansgError, match="NAME=TOKEN"):
        TokenRegistry.from_settings(Settings(tokens="a1"))


@pytest.mark.parametrize("metadata,token", [
    ((("authorization", "Bearer abc"),), "abc"), ((("authorization", "Basic abc"),), None), ((), None),
    ((("authorization", "Bearer "),), None)])
def test_bearer_token_parsing(metadata, token):
    assert bearer_token(metadata) == token


def test_insecure_mode_is_loopback_only():
    require_safe_binding("127.0.0.1:50051", True)
    require_safe_binding("[::1]:50051", True)
    require_safe_binding("0.0.0.0:50051", False)
    with pytest.raises(UrbansgError, match="non-loopback"):
        require_safe_binding("0.0.0.0:50051", True)
    with pytest.raises(UrbansgError, match="non-loopback"):
        require_safe_binding("192.168.1.5:50051", True)


def test_no_tokens_and_not_insecure_refuses_to_start():
    with pytest.raises(UrbansgError, match="no bearer tokens configured"):
        authenticator_for(Settings(listen="127.0.0.1:0"))
