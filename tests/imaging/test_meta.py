"""worker.imaging.meta: the JSON row form of ImageMeta."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.phantoms.dicom import write_xa
from worker.imaging.ingest import ingest
from worker.imaging.meta import meta_from_json, meta_to_json


def test_meta_json_round_trip_without_patient_data(tmp_path, series):
    xa = ingest([write_xa(np.zeros((2, 6, 7), np.uint8), path=tmp_path / "xa.dcm")], workdir=tmp_path).meta
    ct = ingest(series, workdir=tmp_path).meta
    for meta in (xa, ct):
        text = json.dumps(meta_to_json(meta))
        assert meta_from_json(json.loads(text)) == meta
        assert "PHANTOM" not in text
    with pytest.raises(ValueError, match="not an ImageMeta"):
        meta_from_json({**meta_to_json(ct), "patient_name": "x"})
