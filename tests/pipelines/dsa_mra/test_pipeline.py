"""The dsa-mra pipeline end to end on the vessel phantom, and its input/parameter errors."""

import dataclasses
import json

import numpy as np
import pytest
import SimpleITK as sitk
from PIL import Image, ImageSequence
from scipy import ndimage

from tests.phantoms.dicom import write_xa
from tests.phantoms.vessels import vessel_case
from worker.imaging.carm import pose_from_positioner, project_points, projection_matrix, rigid_matrix
from worker.imaging.fusion import PLANES
from worker.imaging.ingest import ingest
from worker.imaging.meta import CArmTags, ImageMeta
from worker.pipelines import PIPELINES
from worker.pipelines.base import PipelineInput, Progress
from worker.pipelines.dsa_mra.mip import VoxelGrid
from worker.pipelines.dsa_mra.params import DsaMraParams
from worker.pipelines.dsa_mra.pipeline import run
from worker.pipelines.dsa_mra.segmentation import segment_dsa
from worker.pipelines.dsa_mra.views import opacified_frame, prepare_views
from worker.pipelines.errors import PipelineError

STAGES = ["geometry", "mip", "segment_mra", "segment_dsa", "extract", "fuzzy", "register", "evaluate", "render"]


def _meta(image: sitk.Image, kind: str, carm: CArmTags | None = None, frames: int = 1) -> ImageMeta:
    return ImageMeta(
        kind=kind,
        modality="MR" if kind == "volume" else "XA",
        size=image.GetSize(),
        spacing=image.GetSpacing(),
        origin=image.GetOrigin(),
        direction=image.GetDirection(),
        carm=carm,
        number_of_frames=frames,
    )


def _inputs(case, carm: CArmTags | None = None):
    dsa = []
    for view in case.views:
        image = sitk.GetImageFromArray(view.dsa.astype(np.float32))
        dsa.append(PipelineInput(image=image, meta=_meta(image, "projection", carm)))
    return {"mra": PipelineInput(image=case.mra, meta=_meta(case.mra, "volume")), "dsa": dsa}


def _geometry(case):
    g = case.views[0].geometry
    return [{"source_detector_mm": g.source_detector_mm, "pixel_spacing_mm": list(g.pixel_spacing_mm)}] * len(
        case.views
    )


def _perturbed(case, params):
    """Initial poses: the true poses with one rigid perturbation of the MRA in view 0's C-arm frame."""
    truth0 = case.views[0].transform_true
    centre = truth0[:3, :3] @ case.volume_centre_mm + truth0[:3, 3]
    moved = rigid_matrix(params=np.asarray(params, dtype=np.float64), center=centre) @ truth0
    return [(view.transform_true @ np.linalg.inv(truth0) @ moved).tolist() for view in case.views]


@pytest.fixture(scope="module")
def three_views():
    return vessel_case(rng=np.random.default_rng(3), n_views=3, dsa_shape=(256, 256), pixel_mm=0.6)


@pytest.fixture(scope="module")
def small():
    return vessel_case(
        rng=np.random.default_rng(5),
        shape=(48, 48, 40),
        spacing_mm=(1.5, 1.5, 1.5),
        dsa_shape=(96, 96),
        pixel_mm=1.5,
        dsa_grid_mm=1.0,
    )


def test_three_views_recover_a_moderate_perturbation_and_write_every_artifact(three_views, tmp_path):
    case = three_views
    truth1 = case.views[1].transform_true
    target = case.mra_seed_mm
    match = project_points(points_mm=target[None], geometry=case.views[1].geometry, transform=truth1)[0]
    params = DsaMraParams.model_validate(
        {
            "geometry": _geometry(case),
            "initial_transform": _perturbed(case, [0.0, 0.0, 20.0, 3.0, -3.0, 3.0]),
            "mra_seed": case.mra_seed_mm.tolist(),
            "dsa_seed": [s.tolist() for s in case.dsa_seed_px],
            "markers": {"mra_mm": case.markers_mm.tolist(), "dsa_px": [v.markers_px.tolist() for v in case.views]},
            "optimizer": {"sigmas_px": [12, 6, 3, 1.5]},  # half of the 0.3 mm-pixel defaults: these pixels are 0.6 mm
            "navigation": {"points_px": [case.dsa_seed_px[0].tolist()], "match_px": [match.tolist()]},
            "evaluation": {"levels": [1], "starts": 1},
        }
    )
    seen = []
    progress = Progress(lambda stage, fraction: seen.append((stage, fraction)))
    result = run(_inputs(case), params, progress, tmp_path)

    report = result.summary["report"]
    assert report["markers"]["rms_mm"] < 1.0
    assert report["markers"]["success"] is True
    assert [s for s in dict.fromkeys(stage for stage, _ in seen) if s in STAGES] == STAGES
    fractions = [f for _, f in seen]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0

    # mutual_geometry "check": each view on its own (one or two passes), then the joint or the combined result
    refinement = report["registration"]["selection_refinement"]["per_view"]
    assert len(refinement) == 3 and all(r["applied"] for r in refinement)
    passes = report["registration"]["passes"]
    assert len(passes) == sum(2 if r["accepted"] else 1 for r in refinement) + 1
    assert [v["energy"] for v in result.summary["views"]] == passes[-1]["energies"]
    assert len(result.summary["views"]) == 3
    document = {**result.summary, "artifacts": [a.name for a in result.artifacts]}
    assert PIPELINES["dsa-mra"].result_document(document) == document
    for view, entry in zip(case.views, result.summary["views"], strict=True):
        transform = np.asarray(entry["transform"])
        np.testing.assert_allclose(
            entry["projection_matrix"], projection_matrix(geometry=view.geometry, transform=transform)
        )
        assert entry["auto_seed"] is False
        pixels = project_points(points_mm=case.markers_mm, geometry=view.geometry, transform=transform)
        assert np.sqrt(np.mean(np.sum((pixels - view.markers_px) ** 2, axis=1))) < 5.0  # pixels of 0.6 mm

    (level,) = report["evaluation"]["levels"]
    assert level["level"] == 1 and level["starts"] == 1 and len(level["rms_mm"]) == 1
    assert report["evaluation"]["gold_rms_mm"] == pytest.approx(report["markers"]["rms_mm"])

    navigation = report["navigation"]["points"][0]
    line = np.asarray(navigation["epipolar_lines"][0])
    assert abs(line @ np.r_[match, 1.0]) < 3.0  # the true correspondence lies on the registered epipolar line (px)
    assert np.linalg.norm(np.asarray(navigation["triangulated"]["point_mm"]) - target) < 2.0
    assert np.linalg.norm(np.asarray(navigation["mra_ray_maximum"]["point_mm"]) - target) < 5.0

    names = {a.name for a in result.artifacts}
    expected = {"mip_selection.png", "annealing.png", "report.json", "reconstruction_3d.nii.gz", "evaluation_plot.png"}
    expected |= {f"{stem}_{i}.png" for stem in ("virtual_dsa_overlay", "vessel_contour", "dsa_mask") for i in range(3)}
    expected |= {f"reconstruction_{kind}_{plane}.png" for kind in ("fusion", "mra") for plane in PLANES}
    assert names == expected
    for artifact in result.artifacts:
        assert artifact.path.parent == tmp_path and artifact.path.stat().st_size > 0
        if artifact.name.endswith(".png"):
            with Image.open(artifact.path) as picture:
                picture.verify()
    carved = sitk.ReadImage(str(tmp_path / "reconstruction_3d.nii.gz"))
    assert carved.GetSize() == case.mra.GetSize()
    truth = sitk.GetArrayFromImage(case.vessel_mask_true) > 0
    assert (sitk.GetArrayFromImage(carved) > 0)[truth].mean() > 0.5
    # Fig. 8: the reconstruction is painted exactly where the stored volume has it, on the slices named
    fusion = report["reconstruction_3d"]["fusion"]
    i, j, k = fusion["centre_index_ijk"]
    assert fusion["slices"] == {"axial": k, "coronal": j, "sagittal": i}
    carved_zyx = sitk.GetArrayFromImage(carved) > 0
    expected_paint = {"axial": carved_zyx[k], "coronal": carved_zyx[::-1, j, :], "sagittal": carved_zyx[::-1, :, i]}
    for plane, painted in expected_paint.items():
        with (
            Image.open(tmp_path / f"reconstruction_fusion_{plane}.png") as fused,
            Image.open(tmp_path / f"reconstruction_mra_{plane}.png") as grey,
        ):
            changed = np.any(np.asarray(fused).astype(int) != np.asarray(grey).astype(int), axis=2)
        assert painted.sum() > 0 and np.array_equal(changed, painted), plane  # identity direction, isotropic MRA
    assert json.loads((tmp_path / "report.json").read_text()) == json.loads(json.dumps(result.summary))


def test_missing_geometry_names_the_dicom_tags(small, tmp_path):
    with pytest.raises(PipelineError) as caught:
        run(_inputs(small), DsaMraParams(), Progress(), tmp_path)
    assert caught.value.code == "missing-geometry"
    assert caught.value.field == "params.geometry"
    assert "(0018,1110)" in caught.value.detail and "(0018,1164)" in caught.value.detail

    tags = CArmTags(source_detector_mm=1000.0, imager_pixel_spacing=(1.5, 1.5))  # no angles, no source distance
    with pytest.raises(PipelineError) as caught:
        run(_inputs(small, tags), DsaMraParams(), Progress(), tmp_path)
    assert caught.value.code == "missing-geometry"
    assert caught.value.field == "params.initial_transform"
    assert "(0018,1510)" in caught.value.detail and "(0018,1111)" in caught.value.detail


def test_per_view_lists_must_match_the_views(small, tmp_path):
    params = DsaMraParams.model_validate({"geometry": _geometry(small) * 2})
    with pytest.raises(PipelineError) as caught:
        run(_inputs(small), params, Progress(), tmp_path)
    assert caught.value.field == "params.geometry"
    assert "one entry per DSA view (1), got 2" in caught.value.detail
    params = DsaMraParams.model_validate({"geometry": _geometry(small), "evaluation": {"levels": [1], "starts": 1}})
    with pytest.raises(PipelineError) as caught:
        run(_inputs(small), params, Progress(), tmp_path)
    assert caught.value.field == "params.evaluation"


@pytest.mark.parametrize("which", ["mra", "dsa"])
def test_seed_outside_any_vessel_is_refused(small, tmp_path, which):
    corner = np.asarray(small.mra.TransformIndexToPhysicalPoint((2, 2, 2)))  # air outside the head
    params = {
        "geometry": _geometry(small),
        "initial_transform": [v.transform_true.tolist() for v in small.views],
        "mra_seed": corner.tolist() if which == "mra" else small.mra_seed_mm.tolist(),
        "dsa_seed": [[3.0, 3.0]] if which == "dsa" else [s.tolist() for s in small.dsa_seed_px],
    }
    with pytest.raises(PipelineError) as caught:
        run(_inputs(small), DsaMraParams.model_validate(params), Progress(), tmp_path)
    assert caught.value.code == "seed-outside-vessel"
    assert caught.value.field == ("params.mra_seed" if which == "mra" else "params.dsa_seed[0]")
    assert not any(tmp_path.iterdir())


def test_frame_of_maximum_opacification():
    rng = np.random.default_rng(0)
    frames = 1.0 + rng.normal(0.0, 0.01, size=(5, 40, 40))
    for k, depth in enumerate([0.0, 0.2, 0.6, 0.3, 0.1]):
        frames[k, 18:22, 5:35] -= depth  # contrast arrives, peaks in frame 2, washes out
    assert opacified_frame(frames=frames, polarity="dark") == 2
    assert opacified_frame(frames=2.0 - frames, polarity="bright") == 2


def test_views_from_dicom_tags_and_a_multi_frame_stack(small):
    dsa = small.views[0].dsa
    stack = np.stack([np.full_like(dsa, np.median(dsa)), dsa, 0.5 * (dsa + np.median(dsa))]).astype(np.float32)
    image = sitk.GetImageFromArray(stack)  # frames along z
    tags = CArmTags(
        source_detector_mm=1100.0,
        source_patient_mm=780.0,
        imager_pixel_spacing=(0.4, 0.3),
        primary_angle_deg=30.0,
        secondary_angle_deg=-10.0,
    )
    inputs = [PipelineInput(image=image, meta=_meta(image, "projection", tags, frames=3))]
    grid = VoxelGrid.from_image(small.mra)
    (view,) = prepare_views(dsa=inputs, grid=grid, params=DsaMraParams())
    assert view.frame == 1
    np.testing.assert_array_equal(view.image, stack[1])
    assert view.geometry.pixel_spacing_mm == (0.3, 0.4)  # (du, dv) from DICOM's [dv, du]
    assert view.geometry.source_detector_mm == 1100.0
    assert view.geometry.principal_point_px == ((dsa.shape[1] - 1) / 2.0, (dsa.shape[0] - 1) / 2.0)
    expected = pose_from_positioner(
        primary_deg=30.0, secondary_deg=-10.0, source_patient_mm=780.0, isocenter_lps=grid.center_lps()
    )
    np.testing.assert_allclose(view.initial_transform, expected)
    (chosen,) = prepare_views(dsa=inputs, grid=grid, params=DsaMraParams(frame=2))
    assert chosen.frame == 2
    with pytest.raises(PipelineError, match="does not exist"):
        prepare_views(dsa=inputs, grid=grid, params=DsaMraParams(frame=3))


def test_bright_polarity_selects_the_same_vessel_as_dark(small):
    grid = VoxelGrid.from_image(small.mra)
    base = {
        "geometry": _geometry(small),
        "initial_transform": [small.views[0].transform_true.tolist()],
        "dsa_seed": [small.dsa_seed_px[0].tolist()],
    }
    dark = DsaMraParams.model_validate(base)
    bright = DsaMraParams.model_validate({**base, "dsa_polarity": "bright"})
    (view,) = prepare_views(dsa=_inputs(small)["dsa"], grid=grid, params=dark)
    inverted = dataclasses.replace(view, image=2.0 - view.image)
    one = segment_dsa(view=view, index=0, grid=grid, params=dark, growth=dark.segmentation.settings())
    two = segment_dsa(view=inverted, index=0, grid=grid, params=bright, growth=bright.segmentation.settings())
    assert one.region.mask.sum() > 20
    np.testing.assert_array_equal(one.region.mask, two.region.mask)
    assert one.region.mask[small.views[0].vessel_mask_true].mean() > 0.2
    assert small.views[0].vessel_mask_true[one.region.mask].mean() > 0.6  # 1.5 mm pixels: the edge is coarse


def test_one_view_from_a_dicom_cine_uses_its_tags_and_its_opacified_frame(three_views, tmp_path):
    case = three_views  # its view 0 alone: one view
    view = case.views[0]
    background = np.full_like(view.dsa, np.median(view.dsa))
    cine = np.rint(4000.0 * np.stack([background, view.dsa, 0.5 * (view.dsa + background)])).astype(np.uint16)
    dv, du = view.geometry.pixel_spacing_mm[::-1]
    path = write_xa(
        cine,
        path=tmp_path / "xa.dcm",
        source_detector_mm=view.geometry.source_detector_mm,
        imager_pixel_spacing=(dv, du),
    )
    uploaded = ingest([path], workdir=tmp_path / "staging")
    assert (
        uploaded.meta.number_of_frames == 3
        and uploaded.meta.carm.source_detector_mm == view.geometry.source_detector_mm
    )
    inputs = {
        "mra": PipelineInput(image=case.mra, meta=_meta(case.mra, "volume")),
        "dsa": [PipelineInput(image=uploaded.image, meta=uploaded.meta, dicom_files=uploaded.dicom_files)],
    }
    params = DsaMraParams.model_validate(
        {
            "initial_transform": _perturbed(case, [0.0, 0.0, -15.0, -2.0, 3.0, 2.0])[:1],
            "mra_seed": case.mra_seed_mm.tolist(),
            "dsa_seed": [case.dsa_seed_px[0].tolist()],
            "markers": {"mra_mm": case.markers_mm.tolist(), "dsa_px": [view.markers_px.tolist()]},
            "optimizer": {"sigmas_px": [12, 6, 3, 1.5]},
        }
    )
    workdir = tmp_path / "job"
    workdir.mkdir()
    result = run(inputs, params, Progress(), workdir)
    (entry,) = result.summary["views"]
    assert entry["frame"] == 1
    np.testing.assert_allclose(
        entry["projection_matrix"], projection_matrix(geometry=view.geometry, transform=np.asarray(entry["transform"]))
    )
    assert result.summary["report"]["markers"]["rms_mm"] < 1.0
    assert "reconstruction_3d.nii.gz" not in {a.name for a in result.artifacts}
    _check_cine(result, workdir, view)


def _check_cine(result, workdir, view) -> None:
    """The cine of the 3-frame view: an APNG Pillow decodes frame by frame; the registered frame is
    the still overlay; in every frame the red overlay lies on the true vessel shadow."""
    assert result.summary["report"]["cine"] == [
        {
            "view": 0,
            "artifact": "cine_overlay_0.png",
            "frames": 3,
            "registered_frame": 1,
            "frame_ms": 250,
            "grey_window": "the registered frame's 1-99.5 % percentile window, for every frame",
        }
    ]
    assert "cine_overlay_0.png" in {a.name for a in result.artifacts}
    with Image.open(workdir / "cine_overlay_0.png") as cine:
        assert cine.is_animated and cine.n_frames == 3
        frames = [np.asarray(frame.convert("RGB")).astype(int) for frame in ImageSequence.Iterator(cine)]
    with Image.open(workdir / "virtual_dsa_overlay_0.png") as still:
        np.testing.assert_array_equal(frames[1], np.asarray(still.convert("RGB")))
    near_shadow = ndimage.binary_dilation(view.vessel_mask_true, iterations=3)
    tints = []
    for frame in frames:
        tint = frame[..., 0] - frame[..., 1]  # 255 · opacity · w: zero on plain grey
        strong = tint >= 0.5 * 0.6 * 255
        assert strong.sum() > 100
        assert near_shadow[strong].mean() > 0.9  # where the overlay is red, the true vessel is
        tints.append(tint)
    # one virtual DSA for the whole run: red − green is 255 · opacity · w whatever the grey below
    assert max(np.abs(t - tints[1]).max() for t in tints) <= 1


def test_every_optimizer_setting_reaches_the_annealing_settings():
    from worker.pipelines.dsa_mra.annealing import AnnealingSettings

    exposed = set(DsaMraParams.model_fields["optimizer"].annotation.model_fields) - {"random_seed"}
    assert exposed == {f.name for f in dataclasses.fields(AnnealingSettings)}
    params = DsaMraParams.model_validate(
        {"optimizer": {"refine_iterations": 0, "restarts": 2, "joint_sigmas_px": [6, 3]}}
    )
    settings = params.optimizer.settings()
    assert settings.refine_iterations == 0 and settings.restarts == 2 and settings.joint_sigmas_px == (6.0, 3.0)
