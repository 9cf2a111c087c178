"""Which callback URLs the service may POST to: the allow-list, default ports, and no private targets.

An allow-list entry (``REGISTRAR_CALLBACK_ALLOWED_HOSTS``) is ``host`` — that host on its scheme's
default port only (80 for http, 443 for https) — or ``host:port``. A host that resolves to a loopback,
private, link-local, multicast or reserved address is refused unless that very address is on the
allow-list (so ``127.0.0.1:9000`` may be listed for a receiver on the same machine, but an
allow-listed name cannot be pointed at the database or the metadata service by DNS).

:func:`vet` also returns the address it checked, and :func:`pinned` builds the request that connects to
exactly that address (the URL's host kept in the ``Host`` header and as the TLS server name, so the
certificate is still checked against it): a DNS answer that changes between the check and the
connection (rebinding) cannot send the callback to an internal address.
"""

from __future__ import annotations

import ipaddress
import socket
from dataclasses import dataclass
from urllib.parse import urlsplit, urlunsplit

DEFAULT_PORTS = {"http": 80, "https": 443}


def target(url: str) -> tuple[str, str, int]:
    """``(scheme, host, port)`` of ``url``; ``ValueError`` with a reason when it is not a usable http(s) URL."""
    if len(url) > 2048:
        msg = "must be at most 2048 characters"
        raise ValueError(msg)
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as exc:
        msg = "is not a valid URL (bad host or port)"
        raise ValueError(msg) from exc
    if parts.scheme not in DEFAULT_PORTS or not parts.hostname:
        msg = "must be an absolute http(s) URL"
        raise ValueError(msg)
    if parts.username is not None or parts.password is not None:
        msg = "must not carry credentials"
        raise ValueError(msg)
    return parts.scheme, parts.hostname.lower(), port if port is not None else DEFAULT_PORTS[parts.scheme]


def _listed(host: str, port: int, scheme: str, allowed: frozenset[str]) -> bool:
    bracketed = f"[{host}]" if ":" in host else host
    return f"{bracketed}:{port}" in allowed or (
        port == DEFAULT_PORTS[scheme] and (host in allowed or bracketed in allowed)
    )


@dataclass(frozen=True)
class Verdict:
    """``refusal``: why the service must not POST to the URL (None: it may); ``address``: the checked IP to
    connect to (None when not resolved or refused)."""

    refusal: str | None
    address: str | None = None


def _internal(ip: ipaddress.IPv4Address | ipaddress.IPv6Address) -> bool:
    return ip.is_loopback or ip.is_private or ip.is_link_local or ip.is_multicast or ip.is_reserved or ip.is_unspecified


def vet(url: str, allowed: frozenset[str], *, resolve: bool = True) -> Verdict:
    """Check ``url`` against ``allowed``; with ``resolve`` every address the host resolves to is checked too
    (each internal one must be allow-listed itself) and the first is the one to connect to."""
    try:
        scheme, host, port = target(url)
    except ValueError as exc:
        return Verdict(str(exc))
    if not _listed(host, port, scheme, allowed):
        return Verdict(f"{host}:{port} is not in REGISTRAR_CALLBACK_ALLOWED_HOSTS")
    if not resolve:
        return Verdict(None)
    try:
        infos = socket.getaddrinfo(host, port, proto=socket.IPPROTO_TCP)
    except (OSError, UnicodeError):
        return Verdict(f"{host} does not resolve")
    addresses = list(dict.fromkeys(str(info[4][0]).split("%", 1)[0] for info in infos))
    if not addresses:
        return Verdict(f"{host} does not resolve")
    for address in addresses:
        ip = ipaddress.ip_address(address)
        if _internal(ip) and not _listed(str(ip), port, scheme, allowed):
            return Verdict(f"{host} resolves to the internal address {ip}, which is not itself allow-listed")
    return Verdict(None, addresses[0])


def refusal(url: str, allowed: frozenset[str], *, resolve: bool = True) -> str | None:
    """Why the service must not POST to ``url`` (a reason to show the client), or None when it may.

    With ``resolve`` the host's addresses are looked up and each private one must be allow-listed itself.
    """
    return vet(url, allowed, resolve=resolve).refusal


@dataclass(frozen=True)
class PinnedRequest:
    """``url`` with its host replaced by the checked address; ``host_header`` and ``sni_hostname`` the
    original host (httpx's ``sni_hostname`` extension: the TLS server name and certificate check)."""

    url: str
    host_header: str
    sni_hostname: str


def pinned(url: str, address: str) -> PinnedRequest:
    """The request for ``url`` that connects to ``address`` (an IP :func:`vet` checked) and nothing else."""
    scheme, host, port = target(url)
    parts = urlsplit(url)
    literal = f"[{address}]" if ":" in address else address
    shown = f"[{host}]" if ":" in host else host
    host_header = shown if port == DEFAULT_PORTS[scheme] else f"{shown}:{port}"
    netloc = f"{literal}:{port}"
    return PinnedRequest(
        url=urlunsplit((scheme, netloc, parts.path or "/", parts.query, "")),
        host_header=host_header,
        sni_hostname=host,
    )
