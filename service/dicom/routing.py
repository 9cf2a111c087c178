"""Routing rules (``REGISTRAR_ROUTES``) and role assignment by modality: automatic jobs, as a PACS router makes.

When a study received over DIMSE or STOW-RS is stable, :func:`route_study` creates one job per
matching rule: the rule's tenant is the receiving tenant, the study holds every modality of
``match.modalities``, ``match.calling_ae`` (if set) is the AE that sent it over DIMSE (a STOW-RS
study has none), and ``match.study_description_regex`` (if set) is found in its StudyDescription.
Roles come from :func:`service.dicom.roles.assign_roles`: dsa views in acquisition order (SeriesDate,
SeriesTime, SeriesNumber), as for a study input from a PACS, whatever order the sender stored them in.
The job's Idempotency-Key is ``route:<rule>:<study UID>``, so a study routes once per rule whatever
happens later (a late series does not make a second job).
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable
from typing import Any

import pydicom
from pydantic import ValidationError
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.api.routes.jobs import submit
from service.config import RouteRule, Settings
from service.dicom.roles import AmbiguousStudy, Candidate, acquisition_order, assign_roles
from service.problems import ProblemError
from service.schemas import JOB_CREATE
from service.store.artifacts import ArtifactStore
from service.store.models import Image

log = logging.getLogger("registrar.routing")


def stored_header(store: ArtifactStore, image: Image) -> pydicom.Dataset | None:
    """The header (no pixels) of the image's first stored DICOM file; ``None`` for an image not from DICOM."""
    files = store.image_dicom_files(image.id)
    return pydicom.dcmread(files[0], stop_before_pixels=True) if files else None


def image_candidate(image: Image, header: pydicom.Dataset | None) -> Candidate:
    """A stored image as a role candidate, sorted by acquisition as a study from a PACS is (SeriesDate,
    SeriesTime, SeriesNumber of its stored DICOM ``header``), then in the order images were stored."""
    info = {"image_id": image.id, "modality": image.modality, "series_instance_uid": image.series_instance_uid}
    values = header if header is not None else pydicom.Dataset()
    try:
        number: int | None = int(float(str(values.get("SeriesNumber", ""))))
    except ValueError:  # absent or not a number
        number = None
    order = acquisition_order(
        date=str(values.get("SeriesDate", "") or "").strip(),
        time=str(values.get("SeriesTime", "") or "").strip(),
        number=number,
        series_instance_uid=image.series_instance_uid or "",
    )
    return Candidate(
        ref=image.id, modality=image.modality, kind=image.kind, order=(*order, image.created_at), info=info
    )


def matches(rule: RouteRule, *, tenant: str, calling_ae: str | None, modalities: set[str], description: str) -> bool:
    match = rule.match
    return (
        rule.tenant == tenant
        and set(match.modalities) <= modalities
        and (match.calling_ae is None or match.calling_ae == calling_ae)
        and (match.study_description_regex is None or re.search(match.study_description_regex, description) is not None)
    )


def route_study(
    session: Session,
    *,
    settings: Settings,
    store: ArtifactStore,
    tenant: str,
    study_instance_uid: str,
    calling_ae: str | None,
    enqueue: Callable[[str], None],
) -> list[str]:
    """Create the jobs the rules ask for on a stable study; returns their ids (existing ones included)."""
    rules = [r for r in settings.route_list if r.tenant == tenant]
    if not rules:
        return []
    images = list(
        session.scalars(select(Image).where(Image.tenant == tenant, Image.study_instance_uid == study_instance_uid))
    )
    modalities = {i.modality for i in images}
    headers = [stored_header(store, i) for i in images]
    description = next((str(h.get("StudyDescription", "") or "") for h in headers if h is not None), "")
    jobs = []
    for rule in rules:
        if not matches(rule, tenant=tenant, calling_ae=calling_ae, modalities=modalities, description=description):
            continue
        try:
            body = JOB_CREATE.validate_python(
                {
                    "pipeline": rule.pipeline,
                    "inputs": assign_roles(
                        rule.pipeline, [image_candidate(i, h) for i, h in zip(images, headers, strict=True)]
                    ),
                    "params": rule.params,
                    "callback_url": rule.callback_url,
                    "export": rule.export,
                }
            )
            job = submit(
                body,
                session=session,
                settings=settings,
                tenant=tenant,
                enqueue=enqueue,
                idempotency_key=f"route:{rule.name}:{study_instance_uid}",
                route=rule.name,
                study_instance_uid=study_instance_uid,
            )
        except ValidationError as exc:
            log.warning(
                "route %s: study %s not routed: the rule makes an invalid job (%d errors)",
                rule.name,
                study_instance_uid,
                exc.error_count(),
            )
            continue
        except AmbiguousStudy as exc:
            log.warning("route %s: study %s not routed: %s", rule.name, study_instance_uid, exc.detail)
            continue
        except ProblemError as exc:
            session.rollback()
            log.warning("route %s: study %s not routed: %s", rule.name, study_instance_uid, exc.body["detail"])
            continue
        jobs.append(job.id)
    return jobs


def route_received(state: Any, tenant: str, study_instance_uid: str, calling_ae: str | None) -> list[str]:
    """:func:`route_study` with the application's ``state`` (sessions, settings, store, enqueue)."""
    with state.sessionmaker() as session:
        return route_study(
            session,
            settings=state.settings,
            store=state.store,
            tenant=tenant,
            study_instance_uid=study_instance_uid,
            calling_ae=calling_ae,
            enqueue=state.enqueue,
        )
