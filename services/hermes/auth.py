"""Hermes' token file: which bearer token may act as which vehicle, monitor or operator.

File layout (YAML)::

    tokens:
      - {token: "s3cret-xc90", role: vehicle, whoami: XC90}
      - {token: "s3cret-mon", role: monitor}
      - {token: "s3cret-ops", role: operator}

Tokens are kept only as SHA-256 digests, so a lookup takes the same time whatever the token is.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from services.common.hermes_protocol import MAX_TOKEN_LENGTH
from services.common.runtime import ConfigError

__all__ = ["ROLES", "Grant", "TokenTable"]

ROLES = ("vehicle", "monitor", "operator")


@dataclass(frozen=True, slots=True)
class Grant:
    """What one token allows: its role, and for a vehicle the one whoami it may subscribe as."""

    role: str
    whoami: str = ""


def _digest(token: str) -> bytes:
    return hashlib.sha256(token.encode("utf-8", "surrogatepass")).digest()


class TokenTable:
    """Token -> Grant.  ``TokenTable.open()`` is the table of a server run without ``--auth``."""

    def __init__(self, grants: Mapping[str, Grant] | None, *, source: str = "<tokens>") -> None:
        self.source = source
        self.enabled = grants is not None
        self._by_digest = {_digest(t): g for t, g in (grants or {}).items()}

    @classmethod
    def open(cls) -> TokenTable:
        return cls(None, source="<open>")

    @classmethod
    def load(cls, path: str | Path) -> TokenTable:
        source = str(path)
        try:
            with open(path, encoding="utf-8") as fh:
                data = yaml.safe_load(fh)
        except OSError as exc:
            raise ConfigError(f"{source}: cannot read auth file: {exc}") from exc
        except yaml.YAMLError as exc:
            raise ConfigError(f"{source}: invalid YAML: {exc}") from exc
        return cls.from_dict(data, source=source)

    @classmethod
    def from_dict(cls, data: Any, *, source: str = "<dict>") -> TokenTable:
        if not isinstance(data, Mapping) or not isinstance(data.get("tokens"), list):
            raise ConfigError(f"{source}: expected a mapping with a 'tokens' list")
        unknown = set(data) - {"tokens"}
        if unknown:
            raise ConfigError(f"{source}: unknown key {sorted(unknown)[0]!r}")
        grants: dict[str, Grant] = {}
        for i, entry in enumerate(data["tokens"]):
            where = f"{source}: tokens[{i}]"
            if not isinstance(entry, Mapping):
                raise ConfigError(f"{where}: expected a mapping")
            extra = set(entry) - {"token", "role", "whoami"}
            if extra:
                raise ConfigError(f"{where}: unknown key {sorted(extra)[0]!r}")
            token, role, whoami = entry.get("token"), entry.get("role"), entry.get("whoami", "")
            if not isinstance(token, str) or not token or len(token) > MAX_TOKEN_LENGTH:
                raise ConfigError(f"{where}: token must be a non-empty string of at most {MAX_TOKEN_LENGTH}")
            if role not in ROLES:
                raise ConfigError(f"{where}: role must be one of {', '.join(ROLES)}, got {role!r}")
            if role == "vehicle":
                if not isinstance(whoami, str) or not whoami:
                    raise ConfigError(f"{where}: a vehicle token needs the whoami it is bound to")
            elif whoami:
                raise ConfigError(f"{where}: only vehicle tokens are bound to a whoami")
            if token in grants:
                raise ConfigError(f"{where}: token listed twice")
            grants[token] = Grant(role, str(whoami))
        return cls(grants, source=source)

    def __len__(self) -> int:
        return len(self._by_digest)

    def lookup(self, token: str | None) -> Grant | None:
        """The grant of ``token``: None for an unknown or missing one; ``Grant("open")`` for anyone when
        the server runs without a token file."""
        if not self.enabled:
            return Grant("open")
        if not token or token.__class__ is not str or len(token) > MAX_TOKEN_LENGTH:
            return None  # missing, too long, or not text (a Subscribe's token that is not UTF-8)
        return self._by_digest.get(_digest(token))

    def allows_vehicle(self, token: str | None, whoami: str) -> bool:
        g = self.lookup(token)
        return g is not None and (g.role == "open" or (g.role == "vehicle" and g.whoami == whoami))

    def allows_monitor(self, token: str | None) -> bool:
        g = self.lookup(token)
        return g is not None and g.role in ("open", "monitor", "operator")

    def allows_operator(self, token: str | None) -> bool:
        g = self.lookup(token)
        return g is not None and g.role in ("open", "operator")
