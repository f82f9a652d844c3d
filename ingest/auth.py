"""Bearer-token authentication and the principals it yields (ingest.admission applies it to every call).

Tokens come from ``URBANSG_TOKENS`` ("agent_id=token,...", "*name=token" for a read-only client)
and/or a JSON file (``URBANSG_TOKENS_FILE``): either {"agent_id": "token", ...} or
{"tokens": [{"token": "...", "agent_id": "a1"}, {"token": "...", "name": "analyst", "scopes": ["read"]}]}.
"""
from __future__ import annotations

import hmac
import ipaddress
import json
from dataclasses import dataclass
from pathlib import Path

import grpc

from urbansg.core.config import Settings
from urbansg.core.errors import UrbansgError

AGENT_SCOPES = frozenset({"ingest", "transforms"})
READER_SCOPES = frozenset({"read", "transforms"})


@dataclass(frozen=True)
class Principal:
    name: str
    agent_id: str | None  # the only agent this principal may write as (None: none, or any when insecure)
    scopes: frozenset[str]
    insecure: bool = False

    def may_write_as(self, agent_id: str) -> bool:
        return "ingest" in self.scopes and (self.insecure or self.agent_id == agent_id)


INSECURE_PRINCIPAL = Principal("insecure-dev", None, AGENT_SCOPES | READER_SCOPES, insecure=True)


class TokenRegistry:
    def __init__(self, principals_by_token: dict[str, Principal]):
        self._by_token = dict(principals_by_token)

    def __len__(self) -> int:
        return len(self._by_token)

    def lookup(self, token: str) -> Principal | None:
        for known, principal in self._by_token.items():  # constant-time compare of every token
            if hmac.compare_digest(known.encode(), token.encode()):
                return principal
        return None

    @classmethod
    def from_settings(cls, settings: Settings) -> "TokenRegistry":
        principals: dict[str, Principal] = {}
        if settings.tokens:
            principals.update(_parse_inline(settings.tokens))
        if settings.tokens_file:
            principals.update(_parse_file(Path(settings.tokens_file)))
        return cls(principals)


def _principal(name: str, token: str, agent_id: str | None = None, scopes=None) -> tuple[str, Principal]:
    if not token:
        raise UrbansgError(f"empty token for {name!r}")
    resolved = frozenset(scopes) if scopes else (AGENT_SCOPES if agent_id else READER_SCOPES)
    return token, Principal(name, agent_id, resolved)


def _parse_inline(text: str) -> dict[str, Principal]:
    entries = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        name, sep, token = item.partition("=")
        if not sep:
            raise UrbansgError(f"URBANSG_TOKENS entry {item!r} is not NAME=TOKEN")
        reader = name.startswith("*")
        key, principal = _principal(name.lstrip("*"), token.strip(), None if reader else name.strip())
        entries[key] = principal
    return entries


def _parse_file(path: Path) -> dict[str, Principal]:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise UrbansgError(f"cannot read the token file {path}: {exc}") from exc
    if isinstance(data, dict) and "tokens" in data:
        return dict(_principal(e.get("name") or e.get("agent_id") or "client", e["token"], e.get("agent_id"),
                               e.get("scopes")) for e in data["tokens"])
    if isinstance(data, dict):
        return dict(_principal(agent, token, agent) for agent, token in data.items())
    raise UrbansgError(f"the token file {path} must hold a JSON object")


def bearer_token(metadata) -> str | None:
    for key, value in metadata or ():
        if key == "authorization":
            scheme, _, token = value.partition(" ")
            return token.strip() if scheme.lower() == "bearer" and token.strip() else None
    return None


class Authenticator:
    """Resolves the principal of a call; servicers use it for authorisation decisions."""

    def __init__(self, registry: TokenRegistry | None):
        self.registry = registry  # None: insecure development mode

    def principal(self, metadata) -> Principal | None:
        if self.registry is None:
            return INSECURE_PRINCIPAL
        token = bearer_token(metadata)
        return None if token is None else self.registry.lookup(token)

    def of_context(self, context: grpc.ServicerContext) -> Principal:
        principal = self.principal(context.invocation_metadata())
        if principal is None:  # the interceptor already refused; this guards direct calls
            context.abort(grpc.StatusCode.UNAUTHENTICATED, "missing or unknown bearer token")
        return principal


def is_loopback(listen: str) -> bool:
    host = listen.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def require_safe_binding(listen: str, insecure: bool) -> None:
    """Insecure mode is for loopback development only; never the silent default elsewhere."""
    if insecure and not is_loopback(listen):
        raise UrbansgError(f"--insecure (no authentication) is refused on the non-loopback address {listen}: "
                           "configure tokens (URBANSG_TOKENS or --tokens-file) or listen on 127.0.0.1")
