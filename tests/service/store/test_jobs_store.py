"""The job rows' worker protocol on a real (SQLite) database: claim, heartbeat takeover, fenced finish, reap."""

from __future__ import annotations

import uuid
from datetime import timedelta

from service.store import jobs as job_rows
from service.store.models import Job, utcnow


def _new(session, *, max_attempts: int = 3) -> str:
    job_id = str(uuid.uuid4())
    job_rows.create(
        session,
        job_id,
        job_rows.NewJob(
            tenant="t",
            pipeline="pet-ct",
            inputs={},
            params={},
            input_images={},
            callback_url=None,
            idempotency_key=None,
            request_hash="h",
            max_attempts=max_attempts,
        ),
    )
    session.commit()
    return job_id


def _age_heartbeat(session, job_id: str, seconds: float) -> None:
    job = session.get(Job, job_id)
    job.heartbeat_at = utcnow() - timedelta(seconds=seconds)
    session.commit()


def test_one_claim_wins(factory):
    with factory() as s:
        job_id = _new(s)
        fresh = utcnow() - timedelta(seconds=60)
        first = job_rows.claim(s, job_id, "w1", stale_before=fresh)
        s.commit()
        second = job_rows.claim(s, job_id, "w2", stale_before=fresh)
        assert first is not None and first.worker_id == "w1" and first.attempts == 1
        assert second is None


def test_a_stale_heartbeat_lets_another_worker_take_over_and_fences_the_first(factory):
    with factory() as s:
        job_id = _new(s)
        job_rows.claim(s, job_id, "w1", stale_before=utcnow() - timedelta(seconds=60))
        s.commit()
        _age_heartbeat(s, job_id, 120)
        taken = job_rows.claim(s, job_id, "w2", stale_before=utcnow() - timedelta(seconds=60))
        s.commit()
        assert taken is not None and taken.worker_id == "w2" and taken.attempts == 2
        assert not job_rows.heartbeat(s, job_id, "w1")
        assert job_rows.finish(s, job_id, "w1", status="succeeded", result={"from": "w1"}) is False
        assert job_rows.finish(s, job_id, "w2", status="succeeded", result={"from": "w2"}) is True
        s.commit()
        s.expire_all()
        assert s.get(Job, job_id).result == {"from": "w2"}


def test_progress_reports_a_requested_cancel(factory):
    with factory() as s:
        job_id = _new(s)
        job = job_rows.claim(s, job_id, "w1", stale_before=utcnow() - timedelta(seconds=60))
        s.commit()
        assert job_rows.set_progress(s, job_id, "w1", "register", 0.5) is False
        job_rows.request_cancel(s, job)
        s.commit()
        assert job_rows.set_progress(s, job_id, "w1", "register", 0.6) is True
        assert job_rows.set_progress(s, job_id, "w-other", "register", 0.6) is None


def test_reap_requeues_stale_jobs_and_reports_exhausted_ones(factory):
    with factory() as s:
        again, spent = _new(s), _new(s, max_attempts=1)
        for job_id in (again, spent):
            job_rows.claim(s, job_id, "w1", stale_before=utcnow() - timedelta(seconds=60))
        s.commit()
        for job_id in (again, spent):
            _age_heartbeat(s, job_id, 120)
        plan = job_rows.reap(s, heartbeat_timeout_s=60, requeue_after_s=3600)
        s.commit()
        assert plan.requeue == [again] and plan.exhausted == [spent] and plan.cancelled == []
        s.expire_all()
        assert s.get(Job, again).status == "queued" and s.get(Job, again).worker_id is None
        assert job_rows.fail_unclaimable(s, spent, {"type": "x"}) is True
        assert job_rows.fail_unclaimable(s, spent, {"type": "x"}) is False  # already final


def test_reap_resends_queued_jobs_whose_message_may_be_lost(factory):
    with factory() as s:
        job_id = _new(s)
        job = s.get(Job, job_id)
        job.enqueued_at = utcnow() - timedelta(seconds=600)
        s.commit()
        assert job_rows.reap(s, heartbeat_timeout_s=60, requeue_after_s=120).requeue == [job_id]
        s.commit()
        assert job_rows.reap(s, heartbeat_timeout_s=60, requeue_after_s=120).requeue == []
