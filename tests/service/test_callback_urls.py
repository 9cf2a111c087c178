"""Callback URL policy: default ports, explicit ports, internal addresses only when listed themselves."""

from __future__ import annotations

from service.callback_urls import refusal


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
