"""The job rows' worker protocol on a real (SQLite) database: claim, heartbeat takeover, fenced finish, reap."""

from __future__ import annotations

import threading
import uuid
from datetime import timedelta

from sqlalchemy import event

from service.store import jobs as job_rows
from service.store.artifacts import ArtifactStore
from service.store.models import Job, utcnow
from tests.service.conftest import make_settings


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
        assert job_rows.fail_unclaimable(s, spent, {"type": "x"}, stale_before=plan.stale_before) is True
        assert job_rows.fail_unclaimable(s, spent, {"type": "x"}, stale_before=plan.stale_before) is False  # final


def test_reap_resends_queued_jobs_whose_message_may_be_lost(factory):
    with factory() as s:
        job_id = _new(s)
        job = s.get(Job, job_id)
        job.enqueued_at = utcnow() - timedelta(seconds=600)
        s.commit()
        assert job_rows.reap(s, heartbeat_timeout_s=60, requeue_after_s=120).requeue == [job_id]
        s.commit()
        assert job_rows.reap(s, heartbeat_timeout_s=60, requeue_after_s=120).requeue == []


def test_a_cancel_racing_a_claim_is_not_lost(factory):
    """The API read the job as queued; a worker claims it before the cancel's UPDATE runs."""
    with factory() as api, factory() as worker:
        job_id = _new(api)
        seen = api.get(Job, job_id)
        assert seen.status == "queued"
        assert job_rows.claim(worker, job_id, "w1", stale_before=utcnow() - timedelta(seconds=60)) is not None
        worker.commit()
        job = job_rows.request_cancel(api, seen)
        api.commit()
        assert job.status == "running" and job.cancel_requested  # the worker stops at its next stage boundary
        assert job_rows.set_progress(worker, job_id, "w1", "register", 0.5) is True


def test_a_cancel_of_a_still_queued_job_cancels_it_and_no_claim_follows(factory):
    with factory() as s:
        job_id = _new(s)
        job = job_rows.request_cancel(s, s.get(Job, job_id))
        s.commit()
        assert job.status == "cancelled" and job.cancel_requested and job.finished_at is not None
        assert job_rows.claim(s, job_id, "w1", stale_before=utcnow() - timedelta(seconds=60)) is None


def test_an_exhausted_job_whose_heartbeat_came_back_is_not_failed(factory, tmp_path, monkeypatch):
    """The reaper found it stale; its worker, only slow, beats again before the reaper fails it."""
    from service import reaper

    with factory() as s:
        job_id = _new(s, max_attempts=1)
        job_rows.claim(s, job_id, "w1", stale_before=utcnow() - timedelta(seconds=60))
        s.commit()
        _age_heartbeat(s, job_id, 120)
    planned = job_rows.reap

    def reap_then_the_worker_beats(session, **kwargs):
        plan = planned(session, **kwargs)
        with factory() as worker:
            assert job_rows.heartbeat(worker, job_id, "w1")
            worker.commit()
        return plan

    monkeypatch.setattr(job_rows, "reap", reap_then_the_worker_beats)
    notified: list[str] = []
    settings = make_settings(tmp_path / "data", heartbeat_timeout_s=60, requeue_after_s=3600)
    store = ArtifactStore(tmp_path / "data")
    plan = reaper.reap_once(factory, settings, enqueue=lambda _: None, notify=notified.append, store=store)
    assert plan.exhausted == [job_id] and notified == []
    with factory() as s:
        assert s.get(Job, job_id).status == "running"


def _queued_and_lost(factory, n: int, age_s: float) -> list[str]:
    with factory() as s:
        ids = [_new(s) for _ in range(n)]
        for job_id in ids:
            s.get(Job, job_id).enqueued_at = utcnow() - timedelta(seconds=age_s)
        s.commit()
    return ids


def test_api_replicas_reaping_at_once_resend_each_lost_message_once(factory):
    """4 replicas read the same 50 lost messages, then each tries to send them again."""
    ids = _queued_and_lost(factory, 50, age_s=600)
    replicas = 4
    read_all = threading.Barrier(replicas)
    sent: list[list[str]] = [[] for _ in range(replicas)]

    def replica(index: int) -> None:
        with factory() as session:
            waited = []

            @event.listens_for(session, "do_orm_execute")
            def _first_update_waits(state):
                if state.is_update and not waited:
                    waited.append(True)
                    read_all.wait(timeout=30)  # every replica has read the candidates

            sent[index] = job_rows.reap(session, heartbeat_timeout_s=60, requeue_after_s=120).requeue
            session.commit()

    threads = [threading.Thread(target=replica, args=(i,)) for i in range(replicas)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    resent = [job_id for batch in sent for job_id in batch]
    assert sorted(resent) == sorted(ids)  # each once, none lost


def test_resends_of_a_lost_message_back_off(factory):
    (job_id,) = _queued_and_lost(factory, 1, age_s=130)
    requeue_after_s = 120

    def resent_after(age_s: float) -> bool:
        with factory() as s:
            s.get(Job, job_id).enqueued_at = utcnow() - timedelta(seconds=age_s)
            s.commit()
            plan = job_rows.reap(s, heartbeat_timeout_s=60, requeue_after_s=requeue_after_s)
            s.commit()
            return plan.requeue == [job_id]

    assert resent_after(1.1 * requeue_after_s)  # first re-send after 1 ×
    assert not resent_after(1.9 * requeue_after_s)  # then 2 ×
    assert resent_after(2.1 * requeue_after_s)
    assert not resent_after(3.9 * requeue_after_s)  # then 4 ×
    assert resent_after(4.1 * requeue_after_s)
    with factory() as s:
        assert s.get(Job, job_id).resends == 3
        job_rows.claim(s, job_id, "w1", stale_before=utcnow() - timedelta(seconds=60))
        s.commit()
        assert s.get(Job, job_id).resends == 0  # a claim proves the message arrived


def test_a_job_killed_by_its_hard_time_limit_fails_once_and_its_scratch_goes(factory, tmp_path):
    """The pool child was killed at the hard limit: the job fails with time-limit, never runs again."""
    from service import reaper
    from service.store.artifacts import ArtifactStore

    store = ArtifactStore(tmp_path / "data")
    with factory() as s:
        job_id = _new(s)
        job_rows.claim(s, job_id, "w1", stale_before=utcnow() - timedelta(seconds=60), hard_limit_s=90)
        s.commit()
        scratch = store.work_dir(job_id, 1)
        job = s.get(Job, job_id)
        job.heartbeat_at = job.deadline_at = utcnow() - timedelta(seconds=120)  # killed, then no heartbeat
        s.commit()
        # the message redelivered after the kill does not start a second attempt
        assert job_rows.claim(s, job_id, "w2", stale_before=utcnow() - timedelta(seconds=60), hard_limit_s=90) is None
    sent: list[str] = []
    settings = make_settings(tmp_path / "data", heartbeat_timeout_s=60, job_time_limit_s=30)
    plan = reaper.reap_once(factory, settings, enqueue=sent.append, notify=sent.append, store=store)
    assert plan.timed_out == [job_id] and plan.requeue == [] and sent == []  # no run message, no callback URL
    with factory() as s:
        job = s.get(Job, job_id)
        assert job.status == "failed" and job.attempts == 1 and job.error["type"].endswith(":time-limit")
    assert not scratch.exists() and not scratch.parent.exists()


def test_a_job_lost_before_its_deadline_is_requeued(factory):
    with factory() as s:
        job_id = _new(s)
        job_rows.claim(s, job_id, "w1", stale_before=utcnow() - timedelta(seconds=60), hard_limit_s=3600)
        s.commit()
        _age_heartbeat(s, job_id, 120)
        plan = job_rows.reap(s, heartbeat_timeout_s=60, requeue_after_s=3600)
        assert plan.requeue == [job_id] and plan.timed_out == []
