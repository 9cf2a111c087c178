"""Callback URL policy: default ports, explicit ports, internal addresses only when listed themselves."""

from __future__ import annotations

import http.server
import socket
import threading

from service.callback_urls import Verdict, pinned, refusal, vet
from worker.callbacks import post_pinned


def test_a_bare_host_allows_only_the_default_port():
    allowed = frozenset({"127.0.0.1"})
    assert refusal("http://127.0.0.1/hook", allowed) is None
    assert "not in" in refusal("http://127.0.0.1:6379/", allowed)
    assert refusal("https://127.0.0.1/", allowed) is None  # https: its default port, 443


def test_an_explicit_port_allows_that_port():
    allowed = frozenset({"127.0.0.1:9000"})
    assert refusal("http://127.0.0.1:9000/x", allowed) is None
    assert refusal("http://127.0.0.1:9001/x", allowed) is not None


def test_a_listed_name_resolving_to_loopback_is_refused():
    reason = refusal("http://localhost:9000/", frozenset({"localhost:9000"}))
    assert reason is not None and "internal address" in reason
    assert refusal("http://localhost:9000/", frozenset({"localhost:9000", "127.0.0.1:9000", "[::1]:9000"})) is None


def test_malformed_urls_are_reasons_not_exceptions():
    for url in ("http://x:99999/", "http://[::1", "", "http:///nohost", "http://" + "a" * 3000):
        assert isinstance(refusal(url, frozenset({"x"})), str)


def test_pinned_keeps_the_host_for_the_header_and_the_tls_name():
    request = pinned("https://hooks.example.org/cb?x=1", "93.184.216.34")
    assert request.url == "https://93.184.216.34:443/cb?x=1"
    assert (request.host_header, request.sni_hostname) == ("hooks.example.org", "hooks.example.org")
    request = pinned("http://hooks.example.org:8080", "2001:db8::1")
    assert request.url == "http://[2001:db8::1]:8080/"
    assert request.host_header == "hooks.example.org:8080"


class _Receiver(http.server.BaseHTTPRequestHandler):
    seen: list[tuple[str, bytes]] = []

    def do_POST(self):
        body = self.rfile.read(int(self.headers["Content-Length"]))
        _Receiver.seen.append((self.headers["Host"], body))
        self.send_response(204)
        self.end_headers()

    def log_message(self, *args):
        pass


def test_delivery_connects_to_the_checked_address_when_dns_rebinds(monkeypatch):
    """The name first resolves to the listed receiver, then (rebinding) to an internal address: the
    delivery still reaches the receiver, because it never asks the resolver again."""
    server = http.server.HTTPServer(("127.0.0.1", 0), _Receiver)
    port = server.server_address[1]
    threading.Thread(target=server.serve_forever, daemon=True).start()
    real = socket.getaddrinfo
    answers = iter(["127.0.0.1", "10.255.255.1", "10.255.255.1"])
    asked: list[str] = []

    def rebinding(host, *args, **kwargs):
        if host != "hooks.rebind.test":
            return real(host, *args, **kwargs)
        asked.append(host)
        return [(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP, "", (next(answers), port))]

    monkeypatch.setattr(socket, "getaddrinfo", rebinding)
    url = f"http://hooks.rebind.test:{port}/cb"
    verdict = vet(url, frozenset({f"hooks.rebind.test:{port}", f"127.0.0.1:{port}"}))
    assert verdict == Verdict(None, "127.0.0.1")
    try:
        response = post_pinned(url, verdict.address, b'{"ok": 1}', {"Content-Type": "application/json"}, timeout_s=5)
    finally:
        server.shutdown()
        server.server_close()
    assert response.status_code == 204
    assert _Receiver.seen == [(f"hooks.rebind.test:{port}", b'{"ok": 1}')]
    assert asked == ["hooks.rebind.test"]  # resolved once, by the check
    assert vet(url, frozenset({f"hooks.rebind.test:{port}", f"127.0.0.1:{port}"})).refusal is not None  # now 10.x
