"""Registrar and a real Orthanc, both inside a private network namespace (Orthanc listens on every interface).

A generated PET/CT study is STOWed into Orthanc and into Registrar, registered with ``export`` and
its REG, resampled PT series and Secondary Capture land in Orthanc in the same study (the REG's
matrix the job's); Orthanc C-STOREs another study to Registrar's SCP, the routing rule makes exactly
one job and its results come back to Orthanc; an unknown calling AE is refused; another tenant
cannot use the node. A dsa-mra study (an MR angiography series and two XA views, stored into Orthanc
last view first) goes both ways too: by its Study UID and routed from Orthanc's C-STORE, its views
meet their per-view params in acquisition order and its overlays come back as Secondary Captures in
the study, pixel for pixel the job's PNGs. The outer test re-runs this module inside the namespace
(``ip netns``).
"""

from __future__ import annotations

import io
import os
import time
from pathlib import Path

import httpx
import numpy as np
import pydicom
import pytest
import SimpleITK as sitk
from PIL import Image
from pydicom.uid import generate_uid

from tests.imaging.test_dicom_conformance import LATERALITY_QUIRK, dciodvfy_errors
from tests.integration.stack import free_port, wait_final
from tests.pacs import dimse, stow
from tests.pacs.orthanc import NAMESPACE_VARIABLE, Orthanc, available, in_private_network, pacs_stack
from tests.phantoms import dicom as phantom_dicom
from tests.phantoms.pet_ct import SIZES, thesis_phantom, write_dicom_series
from tests.phantoms.vessels import small_vessel_case
from worker.imaging.dicom_out import registration_matrix

INSIDE = os.environ.get(NAMESPACE_VARIABLE)
pytestmark = pytest.mark.skipif(available() is not None, reason=available() or "")
inside = pytest.mark.skipif(not INSIDE, reason="runs inside the private network namespace")


def test_registrar_and_orthanc_in_a_private_network() -> None:
    if INSIDE:
        pytest.skip("this is the inner run")
    run = in_private_network(__file__)
    assert run.returncode == 0, run.stdout[-6000:] + run.stderr[-3000:]
    assert " passed" in run.stdout and "skipped" not in run.stdout.replace("1 skipped", ""), run.stdout[-3000:]


def _case(directory: Path, seed: int) -> dict:
    case = thesis_phantom(**SIZES["small"], rng=np.random.default_rng(seed))
    study = generate_uid()
    files = {
        modality: write_dicom_series(
            image, directory / modality, modality=modality, study_uid=study, frame_uid=generate_uid()
        )
        for modality, image in (("CT", case.ct), ("PT", case.pet))
    }
    params = {
        "method": "landmarks",
        "landmark_transform": "rigid",
        "landmarks": {"fixed_mm": case.points_fixed_mm.tolist(), "moving_mm": case.points_moving_mm.tolist()},
    }
    return {"study": study, "files": files, "params": params}


#: A quick dsa-mra registration from the true poses (one blur level, two trajectories, no restart, scan or
#: per-view stage): the plumbing is under test, not the search.
_QUICK = {
    "sigmas_px": [3.0],
    "joint_sigmas_px": [3.0],
    "trajectories_per_level": 2,
    "restarts": 0,
    "depth_scan_mm": 0,
    "view_sigmas_px": [],
    "refine_iterations": 5,
}


def _dsa_case(directory: Path, seed: int) -> dict:
    """One study: the 64 x 64 x 48 MRA (1.2 mm) as an MR series and two 256 x 256 XA views, one series each,
    acquired view 0 then view 1 (SeriesTime) but numbered the other way; the C-arm geometry is in their tags,
    the params are per view in acquisition order."""
    case = small_vessel_case(rng=np.random.default_rng(seed), n_views=2)
    study = generate_uid()
    mra = phantom_dicom.write_dicom_series(
        np.rint(sitk.GetArrayFromImage(case.mra)).astype(np.uint16),
        directory=directory / "MR",
        modality="MR",
        spacing=case.mra.GetSpacing(),
        origin=case.mra.GetOrigin(),
        study_uid=study,
        frame_uid=generate_uid(),
    )
    views = [
        phantom_dicom.write_xa(
            np.rint(4000.0 * np.clip(view.dsa, 0.0, None)).astype(np.uint16),
            path=directory / f"xa{index}.dcm",
            source_detector_mm=view.geometry.source_detector_mm,
            imager_pixel_spacing=tuple(view.geometry.pixel_spacing_mm[::-1]),
            study_uid=study,
            series_number=2 - index,
            series_date="20260101",
            series_time=f"10{index:02d}00",
        )
        for index, view in enumerate(case.views)
    ]
    params = {
        "initial_transform": [view.transform_true.tolist() for view in case.views],
        "mra_seed": case.mra_seed_mm.tolist(),
        "dsa_seed": [seed_px.tolist() for seed_px in case.dsa_seed_px],
        "markers": {"mra_mm": case.markers_mm.tolist(), "dsa_px": [view.markers_px.tolist() for view in case.views]},
        "optimizer": _QUICK,
    }
    shape = case.views[0].dsa.shape
    return {"study": study, "files": {"MR": mra, "XA": views}, "params": params, "view_shape": shape}


@pytest.fixture(scope="module")
def cases(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("studies")
    return {
        "stow": _case(root / "stow", 1),
        "routed": _case(root / "routed", 2),
        "by_ref": _case(root / "by_ref", 3),
        "dsa_by_ref": _dsa_case(root / "dsa_by_ref", 41),
        "dsa_routed": _dsa_case(root / "dsa_routed", 42),
    }


@pytest.fixture(scope="module")
def world(tmp_path_factory, cases):
    scp_port = free_port()
    orthanc = Orthanc(modalities={"registrar": ["REGISTRAR", "127.0.0.1", scp_port]})
    nodes = [
        {
            "name": "orthanc",
            "tenants": ["alpha"],
            "dicomweb_url": orthanc.dicomweb_url,
            "ae_title": orthanc.ae_title,
            "host": "127.0.0.1",
            "port": orthanc.dicom_port,
        },
        {  # the same Orthanc as a DIMSE-only node: C-FIND at creation, C-MOVE into the SCP to retrieve
            "name": "orthanc-dimse",
            "tenants": ["alpha"],
            "ae_title": orthanc.ae_title,
            "host": "127.0.0.1",
            "port": orthanc.dicom_port,
        },
    ]
    routes = [  # what Orthanc sends: each study modality pair to its pipeline, results exported back to Orthanc
        {
            "name": name,
            "tenant": "alpha",
            "pipeline": pipeline,
            "export": ["orthanc"],
            "match": {"modalities": modalities, "calling_ae": orthanc.ae_title},
            "params": cases[case]["params"],
        }
        for name, pipeline, modalities, case in (
            ("petct-orthanc", "pet-ct", ["CT", "PT"], "routed"),
            ("dsamra-orthanc", "dsa-mra", ["MR", "XA"], "dsa_routed"),
        )
    ]
    data_dir = tmp_path_factory.mktemp("registrar") / "data"
    stack = pacs_stack(
        data_dir,
        scp_port=scp_port,
        peers=f"{orthanc.ae_title}:alpha",
        nodes=nodes,
        routes=routes,
    )
    try:
        stack.start_api()
        stack.start_worker()
        yield {"orthanc": orthanc, "stack": stack, "scp_port": scp_port, "data_dir": data_dir}
    finally:
        stack.stop()
        orthanc.stop()


def _stow(url: str, files: list[Path], headers: dict | None = None) -> int:
    content, content_type = stow.body(files)
    return httpx.post(
        f"{url}/studies", content=content, headers={**(headers or {}), "Content-Type": content_type}, timeout=120
    ).status_code


def _routed(client, study: str, timeout_s: float = 120) -> list[dict]:
    """The jobs of ``study`` once there is one (or after ``timeout_s``)."""
    deadline = time.monotonic() + timeout_s
    while True:
        routed = [j for j in client.get("/v1/jobs").json()["data"] if j["study_instance_uid"] == study]
        if routed or time.monotonic() > deadline:
            return routed
        time.sleep(0.3)


def _exported(client, job_id: str, timeout_s: float = 120) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if all(e["status"] in ("sent", "failed") for e in job["exports"]) or time.monotonic() > deadline:
            return job
        time.sleep(0.3)


def _check_results_in_orthanc(orthanc: Orthanc, case: dict, job: dict) -> None:
    series = orthanc.series(case["study"])
    inputs = {pydicom.dcmread(files[0]).SeriesInstanceUID for files in case["files"].values()}
    new = [s for s in series if s["series_instance_uid"] not in inputs]
    assert sorted(s["modality"] for s in new) == ["OT", "PT", "REG"], series  # same study, new series
    pt = next(s for s in new if s["modality"] == "PT")
    assert len(pt["instances"]) == len(case["files"]["CT"])  # the PET on the CT grid
    reg_instance = next(s for s in new if s["modality"] == "REG")["instances"][0]
    reg = pydicom.dcmread(io.BytesIO(orthanc.instance_file(reg_instance)))
    assert reg.StudyInstanceUID == case["study"]
    pet_frame = pydicom.dcmread(case["files"]["PT"][0]).FrameOfReferenceUID
    np.testing.assert_allclose(
        np.linalg.inv(registration_matrix(reg, pet_frame)), np.array(job["result"]["transform"]["matrix"]), atol=1e-9
    )


@inside
def test_pacs_node_status_and_tenants(world) -> None:
    stack = world["stack"]
    with stack.client("alpha") as alpha, stack.client("beta") as beta:
        nodes = alpha.get("/v1/pacs").json()["data"]
        assert [(n["name"], n["status"]) for n in nodes] == [("orthanc", "online"), ("orthanc-dimse", "online")], nodes
        assert beta.get("/v1/pacs").json()["data"] == []
        refused = beta.post(
            "/v1/jobs", json={"pipeline": "pet-ct", "inputs": {"fixed": "x", "moving": "y"}, "export": ["orthanc"]}
        )
        assert refused.status_code == 422
        foreign = beta.post(
            "/v1/jobs",
            json={"pipeline": "pet-ct", "inputs": {"study": {"pacs": "orthanc", "study_instance_uid": generate_uid()}}},
        )
        assert foreign.status_code == 422 and foreign.json()["type"].endswith(":unknown-pacs-node"), foreign.text
    assert dimse.echo(world["scp_port"], calling="STRANGER") is None
    assert dimse.echo(world["scp_port"], calling=world["orthanc"].ae_title) == 0


@inside
def test_stow_job_with_export_lands_in_the_study(world, cases) -> None:
    orthanc, stack, case = world["orthanc"], world["stack"], cases["stow"]
    files = case["files"]["CT"] + case["files"]["PT"]
    assert _stow(orthanc.dicomweb_url, files) == 200
    with stack.client("alpha") as client:
        content, content_type = stow.body(files)
        assert (
            client.post("/v1/dicomweb/studies", content=content, headers={"Content-Type": content_type}).status_code
            == 200
        )
        images = {
            i["modality"]: i["id"]
            for i in client.get("/v1/images", params={"study_instance_uid": case["study"]}).json()["data"]
        }
        created = client.post(
            "/v1/jobs",
            json={
                "pipeline": "pet-ct",
                "params": case["params"],
                "export": ["orthanc"],
                "inputs": {"fixed": images["CT"], "moving": images["PT"]},
            },
        )
        assert created.status_code == 202, created.text
        job = wait_final(client, created.json()["id"])
        assert job["status"] == "succeeded", job.get("error")
        job = _exported(client, job["id"])
    export = job["exports"][0]
    assert export["status"] == "sent" and export["node"] == "orthanc", export
    assert len(export["sop_instance_uids"]) == 1 + len(case["files"]["CT"]) + 1
    _check_results_in_orthanc(orthanc, case, job)


@inside
def test_orthanc_c_store_routes_exactly_one_job_and_results_come_back(world, cases) -> None:
    orthanc, stack, case = world["orthanc"], world["stack"], cases["routed"]
    assert _stow(orthanc.dicomweb_url, case["files"]["CT"] + case["files"]["PT"]) == 200
    try:
        orthanc.send("registrar", [orthanc.study_id(case["study"])])
    except RuntimeError as exc:
        raise AssertionError(f"{exc}\n{stack.log('api')[-3000:]}") from None
    with stack.client("alpha") as client:
        routed = _routed(client, case["study"])
        assert len(routed) == 1 and routed[0]["route"] == "petct-orthanc"
        job = wait_final(client, routed[0]["id"])
        assert job["status"] == "succeeded", job.get("error")
        job = _exported(client, job["id"])
        assert job["exports"][0]["status"] == "sent", job["exports"]
        _check_results_in_orthanc(orthanc, case, job)
        inputs = {pydicom.dcmread(files[0]).SeriesInstanceUID for files in case["files"].values()}
        originals = [x["id"] for x in orthanc.series(case["study"]) if x["series_instance_uid"] in inputs]
        orthanc.send("registrar", originals)  # the study sent again: still one job for the rule
        time.sleep(4)
        again = [j for j in client.get("/v1/jobs").json()["data"] if j["study_instance_uid"] == case["study"]]
        assert [j["id"] for j in again] == [job["id"]]


def _by_study(client, node: str, case: dict, pipeline: str = "pet-ct", **extra):
    return client.post(
        "/v1/jobs",
        json={
            "pipeline": pipeline,
            "params": case["params"],
            "inputs": {"study": {"pacs": node, "study_instance_uid": case["study"]}},
            **extra,
        },
    )


def _canonical(data_dir: Path, image_id: str) -> tuple[np.ndarray, tuple, tuple, tuple]:
    image = sitk.ReadImage(str(data_dir / "images" / image_id / "image.mha"))
    return sitk.GetArrayFromImage(image), image.GetSpacing(), image.GetOrigin(), image.GetDirection()


@inside
def test_a_study_by_uid_is_retrieved_registered_and_exported_and_c_move_gives_what_wado_rs_gives(world, cases) -> None:
    orthanc, stack, case = world["orthanc"], world["stack"], cases["by_ref"]
    assert _stow(orthanc.dicomweb_url, case["files"]["CT"] + case["files"]["PT"]) == 200
    with stack.client("alpha") as client:
        wado = _by_study(client, "orthanc", case, export=["orthanc"])
        moved = _by_study(client, "orthanc-dimse", case)
        assert wado.status_code == 202 and moved.status_code == 202, (wado.text, moved.text)
        wado_job, moved_job = (wait_final(client, r.json()["id"]) for r in (wado, moved))
        for job in (wado_job, moved_job):
            assert job["status"] == "succeeded", f"{job.get('error')}\n{stack.log('worker')[-5000:]}"
        assert wado_job["study_instance_uid"] == moved_job["study_instance_uid"] == case["study"]
        wado_job = _exported(client, wado_job["id"])
        assert wado_job["exports"][0]["status"] == "sent", wado_job["exports"]
        _check_results_in_orthanc(orthanc, case, wado_job)
        np.testing.assert_allclose(
            moved_job["result"]["transform"]["matrix"], wado_job["result"]["transform"]["matrix"], atol=1e-12
        )
        # each way retrieved its own image of each series, voxel for voxel and mm for mm the same
        images = client.get("/v1/images", params={"study_instance_uid": case["study"]}).json()["data"]
        by_series: dict[str, list[str]] = {}
        for image in images:
            by_series.setdefault(image["series_instance_uid"], []).append(image["id"])
        inputs = {pydicom.dcmread(files[0]).SeriesInstanceUID for files in case["files"].values()}
        assert set(by_series) == inputs and all(len(ids) == 2 for ids in by_series.values()), by_series
        for first, second in by_series.values():
            a, b = _canonical(world["data_dir"], first), _canonical(world["data_dir"], second)
            np.testing.assert_array_equal(a[0], b[0])
            assert a[1:] == b[1:]
        # the C-MOVEd instances landed for the job: Orthanc's AE is a routing peer, yet no routed job appeared
        jobs = [j["id"] for j in client.get("/v1/jobs").json()["data"] if j["study_instance_uid"] == case["study"]]
        assert sorted(jobs) == sorted([wado_job["id"], moved_job["id"]])
        # the exported PET series is a second PT in the study: a job by its Study UID is now ambiguous
        again = _by_study(client, "orthanc", case)
        assert again.status_code == 422 and again.json()["type"].endswith(":ambiguous-study"), again.text
        candidates = again.json()["errors"]
        assert sorted(c["role"] for c in candidates) == ["fixed", "moving", "moving"], candidates
        assert all(c["instances"] >= 1 and c["modality"] in ("CT", "PT") for c in candidates), candidates


def _series_uid(path: Path) -> str:
    return pydicom.dcmread(path, stop_before_pixels=True).SeriesInstanceUID


def _check_dsa_job(case: dict, job: dict) -> None:
    """Succeeded with the markers on target: the views met their own params (a swap fails the DSA seed)."""
    assert job["status"] == "succeeded", job.get("error")
    assert job["result"]["report"]["markers"]["success"] is True, job["result"]["report"]["markers"]
    assert len(job["result"]["views"]) == len(case["files"]["XA"])


def _check_overlays_in_orthanc(orthanc: Orthanc, client, case: dict, job: dict, scratch: Path) -> None:
    """Each view's two overlays are Secondary Captures of one new series in the MRA's study, the MR's patient and study
    modules, what ``exports`` records, pixel for pixel the job's PNG artifacts, no dciodvfy error the MR lacks."""
    export = job["exports"][0]
    assert export["status"] == "sent" and export["node"] == "orthanc", export
    inputs = {_series_uid(path) for path in (case["files"]["MR"][0], *case["files"]["XA"])}
    new = [s for s in orthanc.series(case["study"]) if s["series_instance_uid"] not in inputs]
    assert [(s["modality"], len(s["instances"])) for s in new] == [("OT", 4)], new  # one series of the overlays
    mr = pydicom.dcmread(case["files"]["MR"][0], stop_before_pixels=True)
    held = {}
    for instance in new[0]["instances"]:
        path = scratch / f"{instance}.dcm"
        path.write_bytes(orthanc.instance_file(instance))
        sc = pydicom.dcmread(path)
        assert sc.SOPClassUID == "1.2.840.10008.5.1.4.1.1.7" and sc.PhotometricInterpretation == "RGB"
        for keyword in ("PatientID", "PatientName", "StudyInstanceUID", "StudyDate"):
            assert sc.get(keyword) == mr.get(keyword), keyword
        assert dciodvfy_errors(path) <= dciodvfy_errors(case["files"]["MR"][0]) | {LATERALITY_QUIRK}
        assert sc.SeriesDescription == "Registrar dsa-mra overlays"
        held[sc.ImageComments] = sc
    assert sorted(sc.SOPInstanceUID for sc in held.values()) == sorted(export["sop_instance_uids"])
    for index in range(len(case["files"]["XA"])):
        for stem in ("virtual_dsa_overlay", "vessel_contour"):
            sc = held.pop(f"{stem}_{index}")
            png = client.get(f"/v1/jobs/{job['id']}/artifacts/{stem}_{index}.png")
            assert png.status_code == 200
            with Image.open(io.BytesIO(png.content)) as image:
                rgb = np.asarray(image.convert("RGB"))
            assert (sc.Rows, sc.Columns) == rgb.shape[:2] == case["view_shape"]
            np.testing.assert_array_equal(sc.pixel_array, rgb)
    assert held == {}


@inside
def test_a_dsa_mra_study_by_uid_gets_roles_by_modality_and_its_overlays_land_in_the_study(
    world, cases, tmp_path
) -> None:
    orthanc, stack, case = world["orthanc"], world["stack"], cases["dsa_by_ref"]
    assert _stow(orthanc.dicomweb_url, case["files"]["MR"] + case["files"]["XA"][::-1]) == 200  # last view first
    with stack.client("alpha") as client:
        created = _by_study(client, "orthanc", case, pipeline="dsa-mra", export=["orthanc"])
        assert created.status_code == 202, created.text
        inputs = created.json()["inputs"]
        assert inputs["mra"]["series_instance_uid"] == _series_uid(case["files"]["MR"][0])
        assert [ref["series_instance_uid"] for ref in inputs["dsa"]] == [_series_uid(f) for f in case["files"]["XA"]]
        job = wait_final(client, created.json()["id"], timeout_s=300)
        assert job["study_instance_uid"] == case["study"]
        _check_dsa_job(case, job)
        job = _exported(client, job["id"])
        _check_overlays_in_orthanc(orthanc, client, case, job, tmp_path)


@inside
def test_orthanc_c_store_of_a_dsa_mra_study_routes_one_job_and_its_overlays_come_back(world, cases, tmp_path) -> None:
    orthanc, stack, case = world["orthanc"], world["stack"], cases["dsa_routed"]
    assert _stow(orthanc.dicomweb_url, case["files"]["MR"] + case["files"]["XA"][::-1]) == 200  # last view first
    held = {s["series_instance_uid"]: s["id"] for s in orthanc.series(case["study"])}
    last_first = [_series_uid(path) for path in (*case["files"]["XA"][::-1], case["files"]["MR"][0])]
    try:  # the study's series, the views last first: they arrive and are stored in that order
        orthanc.send("registrar", [held[uid] for uid in last_first])
    except RuntimeError as exc:
        raise AssertionError(f"{exc}\n{stack.log('api')[-3000:]}") from None
    with stack.client("alpha") as client:
        routed = _routed(client, case["study"])
        assert [j["route"] for j in routed] == ["dsamra-orthanc"], routed
        images = client.get("/v1/images", params={"study_instance_uid": case["study"]}).json()["data"]
        by_series = {i["series_instance_uid"]: i["id"] for i in images}
        assert routed[0]["inputs"] == {
            "mra": by_series[_series_uid(case["files"]["MR"][0])],
            "dsa": [by_series[_series_uid(f)] for f in case["files"]["XA"]],
        }
        job = wait_final(client, routed[0]["id"], timeout_s=300)
        _check_dsa_job(case, job)
        job = _exported(client, job["id"])
        _check_overlays_in_orthanc(orthanc, client, case, job, tmp_path)
        assert [j["id"] for j in _routed(client, case["study"])] == [job["id"]]  # still one job for the study
