"""``REGISTRAR_API_WORKERS``: several API processes, of which exactly one runs the reaper and the storage SCP."""

from __future__ import annotations

import os

import pytest

from service import cli
from service import main as service_main
from tests.service.conftest import KEYS, make_settings


@pytest.fixture
def held(monkeypatch) -> list[int]:
    """The lock descriptors this test's "processes" take, closed afterwards (releasing the lock)."""
    fds: list[int] = []
    monkeypatch.setattr(service_main, "_held", fds)
    yield fds
    for fd in fds:
        os.close(fd)


def test_the_first_process_takes_the_lock_and_a_replacement_takes_it_after_the_holder(tmp_path, held):
    settings = make_settings(tmp_path / "data")
    assert service_main.take_singleton(settings) is True
    assert service_main.take_singleton(settings) is False  # a second process (another open file) is refused
    os.close(held.pop())  # the holder exits
    assert service_main.take_singleton(settings) is True


def test_only_the_lock_holder_runs_the_reaper_and_the_scp(tmp_path, held, monkeypatch):
    for name, value in {
        "REGISTRAR_DATA_DIR": str(tmp_path / "data"),
        "REGISTRAR_API_KEYS": ",".join(f"{t}:{k}" for t, k in KEYS.items()),
        "REGISTRAR_SECRET_KEY": "test-secret",
        "REGISTRAR_DICOM_PORT": "11112",
        "REGISTRAR_DICOM_PEERS": "MODALITY:alpha",
    }.items():
        monkeypatch.setenv(name, value)
    built = []
    monkeypatch.setattr(
        service_main, "create_app", lambda settings, run_reaper: built.append((settings.dicom_port, run_reaper))
    )
    for _ in range(3):
        service_main.app_from_environment()
    assert built == [(11112, True), (None, False), (None, False)]


def test_serve_starts_that_many_processes_through_the_factory(tmp_path, monkeypatch):
    import uvicorn

    settings = make_settings(tmp_path / "data", api_workers=3)
    monkeypatch.setattr("service.config.load_settings", lambda: settings)
    monkeypatch.setenv("REGISTRAR_READY_NEEDS_WORKER", "0")  # serve sets it for its processes; restored after
    calls = []
    monkeypatch.setattr(uvicorn, "run", lambda app, **options: calls.append((app, options)))
    cli.main(["serve", "--no-worker", "--port", "18999"])
    [(app, options)] = calls
    assert app == "service.main:app_from_environment"
    assert options["factory"] is True and options["workers"] == 3 and options["port"] == 18999
