"""Retention of ``received_series`` rows (they name a patient's study and series): with their image on
``DELETE /v1/images/{id}``, and by ``REGISTRAR_RETENTION_DAYS`` (stored ones with their image, failed ones alone)."""

from __future__ import annotations

import uuid
from datetime import timedelta

from sqlalchemy import select

from service.reaper import purge_expired
from service.store.artifacts import ArtifactStore
from service.store.models import Image, ReceivedSeries, utcnow
from tests.service.conftest import add_image, make_settings


def _series(session, *, status: str, image_id: str | None = None, age_days: float = 0.0) -> str:
    when = utcnow() - timedelta(days=age_days)
    row = ReceivedSeries(
        id=str(uuid.uuid4()),
        tenant="alpha",
        calling_ae="MODALITY",
        study_instance_uid="1.2.3",
        series_instance_uid=f"1.2.3.{uuid.uuid4().int % 10**6}",
        status=status,
        image_id=image_id,
        first_received_at=when,
        last_received_at=when,
    )
    session.add(row)
    session.commit()
    return row.id


def _remaining(session) -> set[str]:
    return set(session.scalars(select(ReceivedSeries.id)).all())


def test_deleting_an_image_deletes_the_series_rows_that_became_it(app_client):
    image_id = add_image(app_client)
    other_id = add_image(app_client)
    with app_client.app.state.sessionmaker() as session:
        mine = _series(session, status="stored", image_id=image_id)
        kept = _series(session, status="stored", image_id=other_id)
    assert app_client.delete(f"/v1/images/{image_id}").status_code == 204
    with app_client.app.state.sessionmaker() as session:
        remaining = _remaining(session)
    assert mine not in remaining and kept in remaining


def test_retention_purges_old_stored_series_with_their_image_and_old_failed_series(factory, tmp_path):
    settings = make_settings(tmp_path / "data", retention_days=30)
    store = ArtifactStore(tmp_path / "data")
    with factory() as session:
        old_image = Image(
            id=str(uuid.uuid4()),
            tenant="alpha",
            kind="volume",
            modality="CT",
            meta={},
            sha256="0" * 64,
            size_bytes=1,
            n_files=1,
            created_at=utcnow() - timedelta(days=40),
        )
        session.add(old_image)
        session.commit()
        stored_old = _series(session, status="stored", image_id=old_image.id, age_days=40)
        failed_old = _series(session, status="failed", age_days=31)
        failed_new = _series(session, status="failed", age_days=29)
        receiving_old = _series(session, status="receiving", age_days=31)  # the SCP's sweep owns these
    assert purge_expired(factory, store, settings) == 1  # the one image (jobs and images are what it counts)
    with factory() as session:
        remaining = _remaining(session)
        assert session.get(Image, old_image.id) is None
    assert remaining == {failed_new, receiving_old}
    assert stored_old not in remaining and failed_old not in remaining
