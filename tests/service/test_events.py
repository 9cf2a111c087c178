"""Job event streams: one shared poller per process, per-tenant and duration caps, resumption by Last-Event-ID."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import update

from service.api.events import JobStreams
from service.api.reads import ReadPool
from service.main import create_app
from service.store.models import Job
from tests.service.conftest import KEYS, add_job, make_settings, statements


def _set_progress(engine, job_id: str, *, status: str = "running", stage: str, fraction: float) -> None:
    with engine.begin() as conn:
        conn.execute(
            update(Job).where(Job.id == job_id).values(status=status, progress_stage=stage, progress_fraction=fraction)
        )


def test_n_streams_on_m_jobs_cost_one_statement_per_quiet_round(factory):
    with factory() as session:
        ids = [add_job(session, status="running") for _ in range(3)]
        session.commit()
        engine = session.get_bind()

    async def scenario() -> None:
        reads = ReadPool(engine, 2)
        streams = JobStreams(reads, interval_s=0.01, max_per_tenant=100, max_duration_s=60)
        watched = [await streams.watch(ids[i % 3]) for i in range(12)]  # 12 streams on 3 jobs
        assert len(streams.watched) == 3 and [streams.watched[i].streams for i in ids] == [4, 4, 4]
        seen = statements(engine)
        for _ in range(5):
            await streams.poll_once()
        assert len(seen) == 5, seen  # quiet rounds: one statement each, whatever the number of streams

        woken = watched[0].changed
        _set_progress(engine, ids[0], stage="registering", fraction=0.75)
        seen.clear()
        await streams.poll_once()
        assert len(seen) == 2, seen  # the round's statement, then the one changed job in full
        assert woken.is_set()
        for w in watched[0::3]:  # every stream on that job shares the new snapshot
            assert w is watched[0] and w.event_id == "running-0.7500-registering"
        assert watched[1].event_id == "running-0.5000-running"
        reads.close()

    asyncio.run(scenario())


def test_a_stream_sends_each_change_once_and_ends_at_the_final_status(factory):
    with factory() as session:
        job_id = add_job(session, status="running")
        session.commit()
        engine = session.get_bind()

    async def scenario() -> list[str]:
        reads = ReadPool(engine, 2)
        streams = JobStreams(reads, interval_s=0.01, max_per_tenant=100, max_duration_s=60)
        streams.admit("alpha")
        watched = await streams.watch(job_id)
        events = []
        async for text in streams.stream("alpha", watched, job_id, None):
            events.append(text.split("\n", 1)[0])
            if len(events) == 1:
                await streams.poll_once()  # nothing changed: nothing sent
                _set_progress(engine, job_id, stage="registering", fraction=0.25)
                await streams.poll_once()
            elif len(events) == 2:
                _set_progress(engine, job_id, status="succeeded", stage="succeeded", fraction=1.0)
                await streams.poll_once()
        assert streams.open_streams == {} and streams.watched == {}  # the slot was released
        reads.close()
        return events

    assert asyncio.run(scenario()) == [
        "id: running-0.5000-running",
        "id: running-0.2500-registering",
        "id: succeeded-1.0000-succeeded",
    ]


def _events(body: str) -> list[str]:
    return [line[4:] for line in body.splitlines() if line.startswith("id: ")]


@pytest.mark.slow  # seconds: a subprocess, a compile or a timed wait; make test runs it
def test_streams_are_capped_per_tenant_and_in_duration(tmp_path):
    settings = make_settings(tmp_path / "data", sse_max_streams_per_tenant=2, sse_max_duration_s=1.0)
    app = create_app(settings, run_reaper=False)
    with TestClient(app, headers={"Authorization": f"Bearer {KEYS['alpha']}"}) as client:
        with app.state.sessionmaker() as session:
            job_id = add_job(session, status="queued")
            beta_job = add_job(session, tenant="beta", status="queued")
            session.commit()
        bodies: list[str] = []
        threads = [
            threading.Thread(target=lambda: bodies.append(client.get(f"/v1/jobs/{job_id}/events").text))
            for _ in range(2)
        ]
        for thread in threads:
            thread.start()
        streams: JobStreams = app.state.streams
        deadline = time.monotonic() + 30
        while streams.open_streams["alpha"] < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        refused = client.get(f"/v1/jobs/{job_id}/events")
        assert refused.status_code == 429 and refused.headers["retry-after"] == "10"
        assert refused.json()["type"].endswith(":too-many-streams")
        beta = client.get(f"/v1/jobs/{beta_job}/events", headers={"Authorization": f"Bearer {KEYS['beta']}"})
        assert beta.status_code == 200  # the cap is per tenant
        for thread in threads:
            thread.join(timeout=30)
        # Each stream ended at the duration cap with the one snapshot of the queued job.
        assert [_events(body) for body in bodies] == [["queued-0.5000-queued"]] * 2
        assert streams.open_streams == {}
        assert client.get(f"/v1/jobs/{job_id}/events").status_code == 200  # slots given back


def test_last_event_id_resumes_and_a_seen_final_event_answers_204(app_client):
    with app_client.app.state.sessionmaker() as session:
        job_id = add_job(session, status="succeeded")
        session.commit()
    first = app_client.get(f"/v1/jobs/{job_id}/events")
    assert first.status_code == 200 and first.headers["content-type"].startswith("text/event-stream")
    assert _events(first.text) == ["succeeded-0.5000-succeeded"]
    again = app_client.get(f"/v1/jobs/{job_id}/events", headers={"Last-Event-ID": "succeeded-0.5000-succeeded"})
    assert again.status_code == 204 and again.text == ""
    older = app_client.get(f"/v1/jobs/{job_id}/events", headers={"Last-Event-ID": "running-0.2500-registering"})
    assert _events(older.text) == ["succeeded-0.5000-succeeded"]
    other = app_client.get(f"/v1/jobs/{job_id}/events", headers={"Authorization": f"Bearer {KEYS['beta']}"})
    assert other.status_code == 404
    assert app_client.app.state.streams.open_streams == {}
