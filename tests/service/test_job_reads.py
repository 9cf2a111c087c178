"""The Core read of the job record (``service.store.job_reads``) against the ORM path it replaced.

Ground truth: ``JobPublic.model_validate(orm_job)`` — the record as the ORM path built it, with its
exports and deliveries loaded through the relationships — for jobs with and without children.
"""

from __future__ import annotations

from service.schemas import JobPublic
from service.store import job_reads
from service.store.models import Delivery, ExportRow, Job
from tests.service.conftest import KEYS, add_job, statements


def _children(session, job_id: str) -> None:
    session.add_all(
        [
            ExportRow(job_id=job_id, node="pacs-b", status="sent", attempts=1, sop_instance_uids=["1.2.3"]),
            ExportRow(job_id=job_id, node="pacs-a", status="failed", attempts=3, error="refused"),
            Delivery(job_id=job_id, status="succeeded", attempt=1, response_status=500, error="boom", seconds=0.1),
            Delivery(job_id=job_id, status="succeeded", attempt=2, response_status=200, delivered=True, seconds=0.1),
        ]
    )
    session.flush()


def _orm_json(session, job_id: str) -> dict:
    job = session.get(Job, job_id, populate_existing=True)
    session.refresh(job, ["deliveries", "export_rows"])
    return JobPublic.model_validate(job).model_dump(mode="json")


def _core_json(record: dict | None) -> dict:
    assert record is not None
    return JobPublic.model_validate(record).model_dump(mode="json")


def test_one_job_reads_as_the_orm_path_shows_it(factory):
    with factory() as session:
        plain = add_job(session, callback_url="https://example.org/cb", export=["pacs-a", "pacs-b"])
        failed = add_job(session, status="failed", route="rule", study_instance_uid="1.2")
        with_children = add_job(session)
        _children(session, with_children)
        session.commit()
        engine = session.get_bind()
        for job_id in (plain, failed, with_children):
            with engine.connect() as conn:
                assert _core_json(job_reads.one(conn, "alpha", job_id)) == _orm_json(session, job_id)
        orm = _orm_json(session, with_children)
    assert [e["node"] for e in orm["exports"]] == ["pacs-a", "pacs-b"]  # the fixture did make children
    assert [d["attempt"] for d in orm["deliveries"]] == [1, 2]


def test_a_job_without_children_costs_one_statement_and_another_tenant_gets_none(factory):
    with factory() as session:
        plain = add_job(session)
        with_children = add_job(session)
        _children(session, with_children)
        session.commit()
        engine = session.get_bind()
    seen = statements(engine)
    with engine.connect() as conn:
        assert job_reads.one(conn, "alpha", plain) is not None
        assert len(seen) == 1
        assert job_reads.one(conn, "alpha", with_children) is not None
        assert len(seen) == 4  # the job, then its exports and its deliveries
        assert job_reads.one(conn, "beta", plain) is None


def test_pages_read_as_the_orm_path_shows_them(factory):
    with factory() as session:
        ids = [add_job(session, age_s=10 - i, status="running" if i % 2 else "succeeded") for i in range(5)]
        _children(session, ids[1])
        add_job(session, tenant="beta")
        session.commit()
        engine = session.get_bind()
        expected = [_orm_json(session, job_id) for job_id in reversed(ids)]
        seen, cursor = [], None
        while True:
            with engine.connect() as conn:
                records, cursor = job_reads.page(conn, "alpha", status=None, pipeline=None, cursor=cursor, limit=2)
            seen += [_core_json(record) for record in records]
            if cursor is None:
                break
        assert seen == expected
        with engine.connect() as conn:
            running, _ = job_reads.page(conn, "alpha", status="running", pipeline=None, cursor=None, limit=10)
        assert [r["id"] for r in running] == [ids[3], ids[1]]


def test_the_api_answers_the_orm_paths_json(app_client):
    with app_client.app.state.sessionmaker() as session:
        job_id = add_job(session, callback_url="https://example.org/cb")
        _children(session, job_id)
        session.commit()
        expected = _orm_json(session, job_id)
    answer = app_client.get(f"/v1/jobs/{job_id}")
    assert answer.status_code == 200 and answer.headers["content-type"] == "application/json"
    assert answer.json() == expected
    assert app_client.get("/v1/jobs").json() == {"data": [expected], "next_cursor": None}
    beta = app_client.get(f"/v1/jobs/{job_id}", headers={"Authorization": f"Bearer {KEYS['beta']}"})
    assert beta.status_code == 404
