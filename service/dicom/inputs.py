"""Job inputs from a PACS by reference, checked on the node when the job is created.

:func:`resolve_pacs_inputs` turns a job body's ``inputs`` into what the job stores: each role an
image id (checked later against the store, as before) or a series reference
``{pacs, series_instance_uid, study_instance_uid, modality}`` that the node confirmed holds a
series of the role's image kind. A study input ``{"study": {pacs, study_instance_uid}}`` becomes
one such reference per role, assigned by modality (:func:`service.dicom.roles.assign_roles`). The
worker retrieves the references before the pipeline runs (``worker.retrieve``).

Problems (all ``ProblemError``): ``422 unknown-pacs-node`` (also a node of another tenant),
``pacs-retrieve-unavailable`` (a DIMSE-only node while the service runs no SCP to C-MOVE into),
``unknown-study``, ``unknown-series``, ``wrong-image-kind``, ``ambiguous-study`` (``errors`` lists
each candidate: role, series UID, modality, number, description, instances); ``502``/``504`` from
:mod:`service.dicom.query`.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel

from service.config import PacsNode, Settings
from service.dicom.query import RemoteSeries, find_series
from service.dicom.roles import AmbiguousStudy, Candidate, assign_roles, kind_of_modality
from service.problems import ProblemError
from service.schemas import PacsSeries, StudyInputs
from worker.pipelines import PIPELINES


def _invalid(code: str, field: str, reason: str) -> ProblemError:
    return ProblemError(422, code, f"{field}: {reason}", errors=[{"field": field, "reason": reason}])


def _node(name: str, field: str, settings: Settings, tenant: str) -> PacsNode:
    node = settings.pacs_node(name, tenant)
    if node is None:  # an unknown node and another tenant's node answer alike
        raise _invalid("unknown-pacs-node", field, f"no PACS node {name!r} (see GET /v1/pacs)")
    if not node.dicomweb_url and settings.dicom_port is None:
        raise _invalid(
            "pacs-retrieve-unavailable",
            field,
            f"PACS node {name!r} speaks only DIMSE, and this service runs no storage SCP (REGISTRAR_DICOM_PORT) "
            "for its C-MOVE",
        )
    return node


def _reference(node: PacsNode, series: RemoteSeries) -> dict[str, Any]:
    return {
        "pacs": node.name,
        "series_instance_uid": series.series_instance_uid,
        "study_instance_uid": series.study_instance_uid,
        "modality": series.modality,
    }


def _series(ref: PacsSeries, field: str, kind: str, settings: Settings, tenant: str) -> dict[str, Any]:
    node = _node(ref.pacs, f"{field}.pacs", settings, tenant)
    found = find_series(
        node,
        calling_ae=settings.dicom_ae,
        timeout_s=settings.pacs_query_timeout_s,
        series_instance_uid=ref.series_instance_uid,
    )
    found = [s for s in found if s.series_instance_uid == ref.series_instance_uid]
    if not found:
        raise _invalid(
            "unknown-series",
            f"{field}.series_instance_uid",
            f"PACS node {ref.pacs!r} has no series {ref.series_instance_uid}",
        )
    series = found[0]
    if kind_of_modality(series.modality) != kind:
        raise _invalid(
            "wrong-image-kind",
            field,
            f"must be a {kind} series, got a {kind_of_modality(series.modality)} ({series.modality or 'no modality'})",
        )
    return _reference(node, series)


def _study(pipeline: str, inputs: StudyInputs, settings: Settings, tenant: str) -> dict[str, Any]:
    study = inputs.study
    node = _node(study.pacs, "inputs.study.pacs", settings, tenant)
    found = find_series(
        node,
        calling_ae=settings.dicom_ae,
        timeout_s=settings.pacs_query_timeout_s,
        study_instance_uid=study.study_instance_uid,
    )
    found = [s for s in found if s.study_instance_uid in ("", study.study_instance_uid)]
    if not found:
        raise _invalid(
            "unknown-study",
            "inputs.study.study_instance_uid",
            f"PACS node {study.pacs!r} has no study {study.study_instance_uid}",
        )
    candidates = [
        Candidate(
            ref=_reference(node, s),
            modality=s.modality,
            kind=kind_of_modality(s.modality),
            order=s.acquisition_order,
            info={
                "series_instance_uid": s.series_instance_uid,
                "modality": s.modality,
                "number": s.number,
                "description": s.description,
                "instances": s.instances,
            },
        )
        for s in found
    ]
    try:
        return assign_roles(pipeline, candidates)
    except AmbiguousStudy as exc:
        raise ProblemError(
            422,
            "ambiguous-study",
            f"inputs.study: study {study.study_instance_uid} on {study.pacs!r} does not give one series per role "
            f"({exc.detail}); name each role's series as {{pacs, series_instance_uid}}",
            errors=[{"field": f"inputs.{c['role']}", "reason": "candidate series", **c} for c in exc.candidates],
        ) from None


def resolve_pacs_inputs(pipeline: str, inputs: BaseModel, *, settings: Settings, tenant: str) -> dict[str, Any]:
    """The job's stored ``inputs``: image ids as given, PACS references checked on their node (see module doc)."""
    if isinstance(inputs, StudyInputs):
        return _study(pipeline, inputs, settings, tenant)
    resolved: dict[str, Any] = {}
    for role in PIPELINES[pipeline].roles:
        value = getattr(inputs, role.name)
        values = value if role.many else [value]
        out = [
            _series(v, f"inputs.{role.name}[{i}]" if role.many else f"inputs.{role.name}", role.kind, settings, tenant)
            if isinstance(v, PacsSeries)
            else v
            for i, v in enumerate(values)
        ]
        resolved[role.name] = out if role.many else out[0]
    return resolved
