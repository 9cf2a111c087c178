"""API keys to tenants: keys are kept only as SHA-256 digests and compared in constant time."""

from __future__ import annotations

import hmac

from service.config import key_digest


class KeyRing:
    """Maps a presented bearer key to its tenant without keeping or comparing plaintext keys."""

    def __init__(self, digests: dict[bytes, str]) -> None:
        """``digests``: SHA-256 digest of each key -> its tenant (``Settings.key_digests``)."""
        self._entries = list(digests.items())

    def tenant_for(self, presented: str) -> str | None:
        """The tenant owning ``presented``; every entry is compared so timing does not tell which matched."""
        digest = key_digest(presented)
        found = None
        for stored, tenant in self._entries:
            if hmac.compare_digest(stored, digest):
                found = tenant
        return found
