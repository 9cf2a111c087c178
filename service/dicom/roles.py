"""Role assignment by modality: the one rule routing rules (stored images) and study inputs (PACS series) share.

pet-ct: CT → ``fixed``, PT → ``moving``; dsa-mra: MR → ``mra``, every XA/RF (X-ray angiography and
radiofluoroscopy) → ``dsa`` in acquisition order. A study that does not give exactly one series
per single role, or none for a role, raises :class:`AmbiguousStudy` listing every candidate.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

#: pipeline → role → (modalities, image kind, many)
ROLE_MODALITIES: dict[str, dict[str, tuple[frozenset[str], str, bool]]] = {
    "pet-ct": {"fixed": (frozenset({"CT"}), "volume", False), "moving": (frozenset({"PT"}), "volume", False)},
    "dsa-mra": {"mra": (frozenset({"MR"}), "volume", False), "dsa": (frozenset({"XA", "RF"}), "projection", True)},
}
#: Modalities whose series are projections (one X-ray view, possibly multi-frame); every other is a volume.
PROJECTION_MODALITIES = frozenset({"XA", "RF"})


def acquisition_order(
    *, date: str, time: str, number: int | None, series_instance_uid: str
) -> tuple[str, str, int, str]:
    """The sort key of a series in its study: SeriesDate (YYYYMMDD) and SeriesTime (HHMMSS.FFFFFF) as text, then
    SeriesNumber, then the UID (a series that gives no date or time still sorts stably; absent values are "" / 0)."""
    return (date, time, number if number is not None else 0, series_instance_uid)


def kind_of_modality(modality: str) -> str:
    """``projection`` for XA/RF, else ``volume``: the image kind a series of ``modality`` becomes when ingested."""
    return "projection" if modality in PROJECTION_MODALITIES else "volume"


@dataclass(frozen=True)
class Candidate:
    """A series that may fill a role: ``ref`` is what the role gets (an image id, a PACS series reference),
    ``order`` sorts by acquisition, ``info`` is how an ambiguous-study problem shows it."""

    ref: Any
    modality: str
    kind: str
    order: tuple[Any, ...]
    info: dict[str, Any] = field(default_factory=dict)


class AmbiguousStudy(Exception):
    """The study does not give one series per role: ``candidates`` lists, per role, the series that could fill it."""

    def __init__(self, detail: str, candidates: list[dict[str, Any]]) -> None:
        super().__init__(detail)
        self.detail = detail
        self.candidates = candidates


def assign_roles(pipeline: str, candidates: list[Candidate]) -> dict[str, Any]:
    """Role → ``ref`` (a list of refs in acquisition order for a many-role) for ``pipeline``; raises
    :class:`AmbiguousStudy` when a role has no candidate or a single role has several."""
    inputs: dict[str, Any] = {}
    problems, listed = [], []
    for role, (modalities, kind, many) in ROLE_MODALITIES[pipeline].items():
        found = sorted((c for c in candidates if c.modality in modalities and c.kind == kind), key=lambda c: c.order)
        listed += [{"role": role, **c.info} for c in found]
        if not found:
            problems.append(f"no {'/'.join(sorted(modalities))} {kind} for {role}")
        elif many:
            inputs[role] = [c.ref for c in found]
        elif len(found) > 1:
            problems.append(f"{len(found)} {'/'.join(sorted(modalities))} series could be {role}")
        else:
            inputs[role] = found[0].ref
    if problems:
        raise AmbiguousStudy("; ".join(problems), listed)
    return inputs
