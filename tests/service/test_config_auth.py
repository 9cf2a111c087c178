"""Settings refuse unsafe starts; keys are matched by digest; cursors and callback signatures round-trip."""

from __future__ import annotations

import hashlib
import hmac
import subprocess
import sys

import pytest
from pydantic import ValidationError

from service.auth import KeyRing
from service.config import Settings
from service.store.jobs import decode_cursor
from worker.callbacks import sign


def test_no_keys_outside_dev_refuses(monkeypatch):
    monkeypatch.delenv("REGISTRAR_API_KEYS", raising=False)
    with pytest.raises(ValidationError, match="no API keys"):
        Settings(dev=False, api_keys="", secret_key="s")


K1, K2 = "k1-" + "a" * 40, "k2-" + "b" * 40


def test_missing_secret_outside_dev_refuses():
    with pytest.raises(ValidationError, match="SECRET_KEY"):
        Settings(dev=False, api_keys=f"a:{K1}", secret_key=None)


def test_dev_mode_generates_a_key():
    settings = Settings(dev=True, api_keys="")
    assert list(settings.key_digests.values()) == ["dev"] and len(settings.dev_key) >= 32
    assert KeyRing(settings.key_digests).tenant_for(settings.dev_key) == "dev"


def test_bad_key_entry_refused():
    with pytest.raises(ValueError, match="tenant:key"):
        Settings(dev=True, api_keys="justakey")


def test_short_key_refused_naming_the_tenant_not_the_key():
    with pytest.raises(ValidationError, match="tenant 'alpha' has 9 characters") as info:
        Settings(dev=True, api_keys="alpha:short-key")
    assert all("short-key" not in error["msg"] for error in info.value.errors())  # what start-up prints


def test_one_key_for_two_tenants_refused():
    with pytest.raises(ValidationError, match="two tenants"):
        Settings(dev=True, api_keys=f"alpha:{K1},beta:{K1}")


def test_no_plaintext_key_is_kept():
    settings = Settings(dev=False, api_keys=f"alpha:{K1}", secret_key="server-secret")
    assert K1 not in repr(settings) and K1 not in settings.model_dump_json() and K1 not in str(settings.__dict__)
    assert "server-secret" not in repr(settings)
    assert KeyRing(settings.key_digests).tenant_for(K1) == "alpha"


@pytest.mark.slow  # seconds: a subprocess, a compile or a timed wait; make test runs it
def test_serve_refuses_to_start_without_keys(tmp_path):
    env = {"PATH": "/usr/bin:/bin", "REGISTRAR_DATA_DIR": str(tmp_path), "HOME": str(tmp_path)}
    proc = subprocess.run(
        [sys.executable, "-m", "service.cli", "serve"], env=env, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode != 0
    assert "refusing to start" in proc.stderr and "no API keys" in proc.stderr


def test_keyring_matches_and_rejects():
    ring = KeyRing(Settings(dev=True, api_keys=f"alpha:{K1},beta:{K2}").key_digests)
    assert ring.tenant_for(K1) == "alpha"
    assert ring.tenant_for(K2) == "beta"
    assert ring.tenant_for(K1 + "x") is None
    assert ring.tenant_for("") is None
    assert all(K1 not in repr(entry) for entry in ring._entries)


def test_celery_config_from_settings():
    settings = Settings(
        dev=True, broker_url="redis://127.0.0.1:6379/0", job_time_limit_s=100, job_time_limit_grace_s=30
    )
    conf = settings.celery_config()
    assert conf["task_acks_late"] and conf["task_reject_on_worker_lost"]
    assert conf["worker_prefetch_multiplier"] == 1
    assert conf["task_soft_time_limit"] == 100 and conf["task_time_limit"] == 130  # soft, then hard after the grace
    assert conf["broker_transport_options"]["visibility_timeout"] > 130
    assert conf["accept_content"] == ["json"] and conf["task_serializer"] == "json"


def test_callback_secret_is_per_tenant():
    settings = Settings(dev=False, api_keys=f"a:{K1},b:{K2}", secret_key="server-secret")
    assert settings.callback_secret("a") != settings.callback_secret("b")
    assert settings.callback_secret("a") == Settings(
        dev=False, api_keys=f"a:{K1}", secret_key="server-secret"
    ).callback_secret("a")


def test_signature_is_hmac_over_timestamp_and_body():
    body = b'{"id": "x"}'
    expected = hmac.new(b"s3cret", b"1700000000." + body, hashlib.sha256).hexdigest()
    assert sign("s3cret", 1700000000, body) == f"sha256={expected}"


def test_cursor_garbage_refused():
    with pytest.raises(ValueError):
        decode_cursor("not-a-cursor")
