"""Series on a PACS node, asked while a job is created: QIDO-RS, or a Study Root C-FIND for a DIMSE-only node.

:func:`find_series` answers the series of one study, or one series by its UID, as
:class:`RemoteSeries`. Each query is bounded by ``timeout_s`` (``REGISTRAR_PACS_QUERY_TIMEOUT_S``);
a node that cannot be reached is ``502 pacs-unreachable``, one that does not answer in time
``504 pacs-timeout`` (``ProblemError``). Callers run it off the event loop (it blocks).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import Any

import httpx
from pydicom.dataset import Dataset
from pynetdicom import AE
from pynetdicom.sop_class import StudyRootQueryRetrieveInformationModelFind  # type: ignore[attr-defined]  # made at import

from service.config import PacsNode
from service.dicom.roles import acquisition_order
from service.pacs_errors import association_problem, http_problem, timed_out, unreachable

#: Attributes asked for each series: (keyword, tag as QIDO-RS spells it).
_FIELDS = (
    ("StudyInstanceUID", "0020000D"),
    ("SeriesInstanceUID", "0020000E"),
    ("Modality", "00080060"),
    ("SeriesNumber", "00200011"),
    ("SeriesDescription", "0008103E"),
    ("SeriesDate", "00080021"),
    ("SeriesTime", "00080031"),
    ("NumberOfSeriesRelatedInstances", "00201209"),
)


@dataclass(frozen=True)
class RemoteSeries:
    """One series as the node describes it; ``number`` and ``instances`` are ``None`` when the node did not say."""

    study_instance_uid: str
    series_instance_uid: str
    modality: str
    number: int | None
    description: str
    date: str  # SeriesDate YYYYMMDD ("" when absent)
    time: str  # SeriesTime HHMMSS.FFFFFF ("" when absent)
    instances: int | None

    @classmethod
    def from_values(cls, values: dict[str, Any]) -> RemoteSeries:
        def text(keyword: str) -> str:
            value = values.get(keyword)
            return "" if value is None else str(value).strip()

        def number(keyword: str) -> int | None:
            try:
                return int(float(text(keyword)))
            except ValueError:
                return None

        return cls(
            study_instance_uid=text("StudyInstanceUID"),
            series_instance_uid=text("SeriesInstanceUID"),
            modality=text("Modality").upper(),
            number=number("SeriesNumber"),
            description=text("SeriesDescription"),
            date=text("SeriesDate"),
            time=text("SeriesTime"),
            instances=number("NumberOfSeriesRelatedInstances"),
        )

    @property
    def acquisition_order(self) -> tuple[str, str, int, str]:
        """Sort key: :func:`service.dicom.roles.acquisition_order` of what the node said."""
        return acquisition_order(
            date=self.date, time=self.time, number=self.number, series_instance_uid=self.series_instance_uid
        )


def _qido_value(item: dict[str, Any], tag: str) -> Any:
    values = item.get(tag, {}).get("Value") or [None]
    value = values[0]
    return value.get("Alphabetic") if isinstance(value, dict) else value


def qido_series(
    node: PacsNode, *, study_instance_uid: str | None, series_instance_uid: str | None, timeout_s: float
) -> list[RemoteSeries]:
    """``GET {dicomweb_url}/series`` matching the UIDs given (QIDO-RS, PS3.18 10.6)."""
    params: list[tuple[str, str | int | float | bool | None]] = [("includefield", tag) for _, tag in _FIELDS]
    if study_instance_uid:
        params.append(("StudyInstanceUID", study_instance_uid))
    if series_instance_uid:
        params.append(("SeriesInstanceUID", series_instance_uid))
    url = f"{str(node.dicomweb_url).rstrip('/')}/series"
    try:
        response = httpx.get(url, params=params, timeout=timeout_s, headers={"Accept": "application/dicom+json"})
    except httpx.HTTPError as exc:
        raise http_problem(node, "QIDO-RS", exc, timeout_s) from None
    if response.status_code in (204, 404):
        return []
    if response.status_code != 200:
        raise unreachable(node, "QIDO-RS", f"HTTP {response.status_code}")
    try:
        items = response.json()
    except json.JSONDecodeError:
        raise unreachable(node, "QIDO-RS", "the answer is not DICOM JSON") from None
    if not isinstance(items, list):
        raise unreachable(node, "QIDO-RS", "the answer is not a list of series")
    return [RemoteSeries.from_values({k: _qido_value(item, tag) for k, tag in _FIELDS}) for item in items]


def c_find_series(
    node: PacsNode,
    *,
    study_instance_uid: str | None,
    series_instance_uid: str | None,
    calling_ae: str,
    timeout_s: float,
) -> list[RemoteSeries]:
    """A Study Root C-FIND at SERIES level (PS3.4 C.4.1) from ``calling_ae``; the whole query within ``timeout_s``."""
    ae = AE(ae_title=calling_ae)
    ae.acse_timeout = ae.dimse_timeout = ae.network_timeout = ae.connection_timeout = timeout_s
    ae.add_requested_context(StudyRootQueryRetrieveInformationModelFind)
    started = time.monotonic()
    assoc = ae.associate(str(node.host), int(node.port or 0), ae_title=str(node.ae_title))
    if not assoc.is_established:
        raise association_problem(node, "C-FIND", rejected=assoc.is_rejected, timeout_s=timeout_s)
    query = Dataset()
    query.QueryRetrieveLevel = "SERIES"
    for keyword, _ in _FIELDS:
        setattr(query, keyword, "")
    query.StudyInstanceUID = study_instance_uid or ""
    query.SeriesInstanceUID = series_instance_uid or ""
    found: list[RemoteSeries] = []
    try:
        for status, identifier in assoc.send_c_find(query, StudyRootQueryRetrieveInformationModelFind):
            if "Status" not in status:  # no answer in time: pynetdicom aborted the association
                raise timed_out(node, "C-FIND", timeout_s)
            code = int(status.Status)
            if code in (0xFF00, 0xFF01) and identifier is not None:
                found.append(RemoteSeries.from_values({k: identifier.get(k) for k, _ in _FIELDS}))
            elif code != 0x0000:
                raise unreachable(node, "C-FIND", f"status {code:#06x}")
            if time.monotonic() - started > timeout_s:
                raise timed_out(node, "C-FIND", timeout_s)
    finally:
        if assoc.is_established:
            assoc.release()
    return found


def find_series(
    node: PacsNode,
    *,
    calling_ae: str,
    timeout_s: float,
    study_instance_uid: str | None = None,
    series_instance_uid: str | None = None,
) -> list[RemoteSeries]:
    """The node's series of ``study_instance_uid``, or the one ``series_instance_uid``: QIDO-RS when the node
    speaks DICOMweb, else C-FIND."""
    if node.dicomweb_url:
        return qido_series(
            node, study_instance_uid=study_instance_uid, series_instance_uid=series_instance_uid, timeout_s=timeout_s
        )
    return c_find_series(
        node,
        study_instance_uid=study_instance_uid,
        series_instance_uid=series_instance_uid,
        calling_ae=calling_ae,
        timeout_s=timeout_s,
    )
