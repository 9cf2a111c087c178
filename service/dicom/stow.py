"""STOW-RS (PS3.18 10.5): a ``multipart/related; type="application/dicom"`` body → image records.

:func:`receive_instances` streams each part to its own file in a staging folder (python-multipart's
push parser, fed about 1 MiB at a time; nothing is held in memory), refusing the body the moment it
crosses the upload size or file-count limit. :func:`store_instances` checks each instance on its own
(:func:`service.dicom.series.check_instance`), groups the accepted ones by series and stores each
series through the upload path (:func:`service.dicom.series.store_series`): the series in one
request are complete. :func:`stow_response` is the PS3.18 answer (``application/dicom+json``): a
ReferencedSOPSequence of the stored instances and a FailedSOPSequence of the others, each with a
FailureReason (PS3.4 status) and an ErrorComment saying why; a failed instance leaves nothing behind.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fastapi import Request
from python_multipart.multipart import MultipartParser, parse_options_header
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from service.config import Settings
from service.dicom.series import InstanceRejected, check_instance, store_series
from service.problems import ProblemError, image_problem_status
from service.store.artifacts import ArtifactStore
from service.uploads import feed_multipart
from worker.imaging.errors import ImageValidationError
from worker.imaging.multipart import DicomParts

DICOM_JSON = "application/dicom+json"
#: FailureReason values (PS3.4 / PS3.18): processing failure, cannot understand, SOP class/study mismatch.
PROCESSING_FAILURE, CANNOT_UNDERSTAND, MISMATCH = 0x0110, 0xC000, 0xA900


@dataclass
class Failure:
    sop_class_uid: str
    sop_instance_uid: str
    reason: int
    comment: str


@dataclass
class Outcome:
    """What became of a request's instances: ``stored`` (SOP class, instance UID) pairs, ``failed`` ones, image ids."""

    stored: list[tuple[str, str]] = field(default_factory=list)
    failed: list[Failure] = field(default_factory=list)
    image_ids: list[str] = field(default_factory=list)
    studies: set[str] = field(default_factory=set)


async def receive_instances(request: Request, *, settings: Settings, folder: Path) -> list[Path]:
    """Stream the body's parts into ``folder`` (the caller removes it); returns the part files in order."""
    content_type, options = parse_options_header(request.headers.get("content-type", ""))
    part_type = options.get(b"type", b"").decode("latin-1").lower()
    if content_type != b"multipart/related" or part_type != "application/dicom" or not options.get(b"boundary"):
        raise ProblemError(
            415,
            "unsupported-media-type",
            'send instances as multipart/related; type="application/dicom" with a boundary',
        )
    parts = DicomParts(folder, settings.upload_limits)
    try:
        await feed_multipart(request, MultipartParser(options[b"boundary"], parts.callbacks()))
    except ImageValidationError as exc:  # over a limit, or a part that is not DICOM
        parts.close()
        raise ProblemError(image_problem_status(exc.code), exc.code, exc.detail) from None
    except Exception as exc:
        parts.close()
        raise ProblemError(400, "malformed-multipart", "the multipart/related body could not be parsed") from exc
    if not parts.complete:
        parts.close()
        raise ProblemError(400, "malformed-multipart", "the multipart/related body ends before its closing boundary")
    if not parts.files:
        raise ProblemError(400, "empty-request", "the request holds no application/dicom part")
    return parts.files


async def store_instances(
    files: list[Path],
    *,
    folder: Path,
    tenant: str,
    settings: Settings,
    store: ArtifactStore,
    session: Session,
    study_instance_uid: str | None = None,
) -> Outcome:
    """Check, group by series and store ``files``; with ``study_instance_uid`` other studies' instances fail."""
    outcome = Outcome()
    series: dict[str, list] = defaultdict(list)
    seen: set[str] = set()
    for index, path in enumerate(files):
        try:
            instance = await run_in_threadpool(
                check_instance, path, settings=settings, workdir=folder / f"check-{index}"
            )
        except InstanceRejected as exc:
            outcome.failed.append(Failure("", "", CANNOT_UNDERSTAND, f"part {index + 1}: {exc.detail}"))
            continue
        if study_instance_uid is not None and instance.study_instance_uid != study_instance_uid:
            outcome.failed.append(
                Failure(
                    instance.sop_class_uid,
                    instance.sop_instance_uid,
                    MISMATCH,
                    f"the instance belongs to study {instance.study_instance_uid}",
                )
            )
        elif instance.sop_instance_uid in seen:
            outcome.failed.append(
                Failure(
                    instance.sop_class_uid,
                    instance.sop_instance_uid,
                    PROCESSING_FAILURE,
                    "the same SOP instance was sent twice in this request",
                )
            )
        else:
            seen.add(instance.sop_instance_uid)
            series[instance.series_instance_uid].append(instance)
    for number, instances in enumerate(series.values()):
        try:
            image = await store_series(
                [i.path for i in instances],
                folder=folder / f"series-{number}",
                tenant=tenant,
                settings=settings,
                store=store,
                session=session,
            )
        except ProblemError as exc:
            outcome.failed.extend(
                Failure(
                    i.sop_class_uid,
                    i.sop_instance_uid,
                    PROCESSING_FAILURE,
                    f"its series failed validation: {exc.body['detail']}",
                )
                for i in instances
            )
            continue
        outcome.stored.extend((i.sop_class_uid, i.sop_instance_uid) for i in instances)
        outcome.image_ids.append(image.id)
        outcome.studies.add(instances[0].study_instance_uid)
    return outcome


def _element(vr: str, *values: Any) -> dict[str, Any]:
    return {"vr": vr, "Value": list(values)} if values else {"vr": vr}


def stow_response(outcome: Outcome) -> tuple[int, dict[str, Any]]:
    """(HTTP status, PS3.18 body): 200 all stored, 202 some failed, 409 none stored."""
    body: dict[str, Any] = {}
    if outcome.stored:
        body["00081199"] = _element(
            "SQ", *({"00081150": _element("UI", cls), "00081155": _element("UI", uid)} for cls, uid in outcome.stored)
        )
    if outcome.failed:
        body["00081198"] = _element(
            "SQ",
            *(
                {
                    "00081150": _element("UI", *filter(None, [f.sop_class_uid])),
                    "00081155": _element("UI", *filter(None, [f.sop_instance_uid])),
                    "00081197": _element("US", f.reason),
                    "00000902": _element("LO", f.comment[:64]),
                }
                for f in outcome.failed
            ),
        )
    status = 200 if not outcome.failed else 202 if outcome.stored else 409
    return status, body
