"""API keys to tenants: keys are kept only as SHA-256 digests and compared in constant time."""

from __future__ import annotations

import hashlib
import hmac


def _digest(key: str) -> bytes:
    return hashlib.sha256(key.encode()).digest()


class KeyRing:
    """Maps a presented bearer key to its tenant without keeping or comparing plaintext keys."""

    def __init__(self, keys: dict[str, str]) -> None:
        self._entries = [(_digest(key), tenant) for key, tenant in keys.items()]

    def tenant_for(self, presented: str) -> str | None:
        """The tenant owning ``presented``; every entry is compared so timing does not tell which matched."""
        digest = _digest(presented)
        found = None
        for stored, tenant in self._entries:
            if hmac.compare_digest(stored, digest):
                found = tenant
        return found
