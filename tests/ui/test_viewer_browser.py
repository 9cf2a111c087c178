"""The viewer in a real headless Chromium (Debian's ``chromium``, driven by Playwright; no browser download).

Against the real stack with real jobs (tests/integration/viewer_jobs.py): the job list, a pet-ct
page (images load, the slice browser changes the slice by keyboard and wheel), a two-view dsa-mra
page (a click draws the epipolar line in the other view and the MRA point on the MIP; the cine slider
shows each frame of view 0's cine overlay), a three-view page (Fig. 8's reconstruction layer), a failed
job's problem. Every test also checks that the page logged no console error and that no request
left 127.0.0.1. Screenshots go to ``$REGISTRAR_SCREENSHOTS`` (``docs/screenshots`` refreshes the README's; default a temporary folder).
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image, ImageSequence
from playwright.sync_api import sync_playwright

from tests.integration.stack import KEYS
from tests.integration.viewer_jobs import CINE_REGISTERED_FRAME, stop_shared, viewer_jobs

pytestmark = pytest.mark.integration

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
# A test run leaves the tree clean: screenshots go to a temporary folder unless REGISTRAR_SCREENSHOTS names
# one (`REGISTRAR_SCREENSHOTS=docs/screenshots` refreshes the README's).
SCREENSHOTS = Path(os.environ.get("REGISTRAR_SCREENSHOTS") or Path(tempfile.gettempdir()) / "registrar-screenshots")
KEY = KEYS["alpha"]


@pytest.fixture(scope="session")
def jobs(tmp_path_factory):
    yield viewer_jobs(tmp_path_factory)
    stop_shared()


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).exists():
        pytest.fail(f"Debian's chromium is needed at {CHROMIUM} (apt-get install chromium)")
    with sync_playwright() as p:
        launched = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=["--no-sandbox"])
        yield launched
        launched.close()


class Page:
    """A fresh tab at 1280×800 that records console errors and every request's URL."""

    def __init__(self, browser, base_url: str, viewport=(1280, 800)) -> None:
        self.base_url = base_url
        self.context = browser.new_context(viewport={"width": viewport[0], "height": viewport[1]})
        self.context.route(lambda url: not url.startswith(base_url), lambda route: route.abort())
        self.page = self.context.new_page()
        self.errors: list[str] = []
        self.urls: list[str] = []
        self.page.on("console", lambda m: self.errors.append(m.text) if m.type == "error" else None)
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.on("request", lambda r: self.urls.append(r.url))

    def login(self, fragment: str = "#/") -> None:
        self.page.goto(f"{self.base_url}/ui/{fragment}")
        self.page.fill("#api-key", KEY)
        self.page.click("#key-form button[type=submit]")

    def check_clean(self) -> None:
        assert self.errors == []
        outside = [u for u in self.urls if not (u.startswith(self.base_url) or u.startswith(f"blob:{self.base_url}"))]
        assert outside == []
        assert self.context.cookies() == []

    def screenshot(self, name: str, height: int | None = None, element: str | None = None) -> None:
        """The viewport, the top ``height`` px of the whole page or the ``element`` (a selector),
        palette-reduced to keep the committed PNG small."""
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        if element is not None:
            png = self.page.locator(element).screenshot()
        else:
            self.page.evaluate("window.scrollTo(0, 0)")
            png = self.page.screenshot(full_page=height is not None)
        shot = Image.open(io.BytesIO(png)).convert("RGB")
        if height is not None:
            shot = shot.crop((0, 0, shot.width, min(shot.height, height)))
        shot.quantize(colors=256).save(SCREENSHOTS / f"{name}.png", optimize=True)


@pytest.fixture
def tab(browser, jobs):
    page = Page(browser, jobs.stack.base_url)
    yield page
    page.context.close()


def _natural_sizes(page, selector: str) -> list[list[int]]:
    page.wait_for_function(
        "s => [...document.querySelectorAll(s)].length > 0 && [...document.querySelectorAll(s)].every(i => i.complete && i.naturalWidth > 0)",
        arg=selector,
    )
    return page.eval_on_selector_all(selector, "imgs => imgs.map(i => [i.naturalWidth, i.naturalHeight])")


def test_job_list_shows_the_jobs_newest_first_and_filters(tab, jobs):
    tab.login()
    page = tab.page
    page.wait_for_selector("#job-rows tr[data-job]")
    ids = page.eval_on_selector_all("#job-rows tr[data-job]", "rows => rows.map(r => r.dataset.job)")
    # created in this order: pet-ct, dsa-mra, the failing dsa-mra (later tests may add newer jobs)
    ours = [jobs.failed_job["id"], jobs.dsa_job["id"], jobs.pet_job["id"]]
    assert [i for i in ids if i in ours] == ours
    assert "succeeded" in page.inner_text(f"tr[data-job='{jobs.pet_job['id']}']")
    assert "failed" in page.inner_text(f"tr[data-job='{jobs.failed_job['id']}']")
    assert page.evaluate("sessionStorage.getItem('registrar.apiKey')") == KEY
    tab.screenshot("job-list")
    page.select_option("#filter-pipeline", "pet-ct")
    page.wait_for_function(
        "() => { const rows = [...document.querySelectorAll('#job-rows tr[data-job]')];"
        " return rows.length > 0 && rows.every(r => r.innerText.includes('pet-ct')); }"
    )
    shown = page.eval_on_selector_all("#job-rows tr[data-job]", "rows => rows.map(r => r.dataset.job)")
    assert jobs.pet_job["id"] in shown and jobs.dsa_job["id"] not in shown  # other tests may add pet-ct jobs
    page.select_option("#filter-status", "failed")
    page.wait_for_selector("#job-rows td[colspan]")  # no failed pet-ct job
    tab.check_clean()


def test_pet_ct_page_shows_images_and_the_slice_browser_moves(tab, jobs):
    tab.login(f"#/jobs/{jobs.pet_job['id']}")
    page = tab.page
    sizes = _natural_sizes(page, "#fused-images img")
    assert len(sizes) == 4 and all(w > 0 and h > 0 for w, h in sizes)
    rendered = page.eval_on_selector_all("#fused-images img", "imgs => imgs.map(i => i.getBoundingClientRect().width)")
    assert all(w > 50 for w in rendered)
    page.wait_for_function("() => document.querySelector('#slice-image').naturalWidth > 0")
    first = page.get_attribute("#slice-image", "data-index")
    first_src = page.get_attribute("#slice-image", "src")
    page.focus("#slice-viewport")
    page.keyboard.press("ArrowUp")
    page.wait_for_function(
        "i => document.querySelector('#slice-image').dataset.index === String(i)", arg=int(first) + 1
    )
    assert page.get_attribute("#slice-image", "src") != first_src
    page.hover("#slice-viewport")
    page.mouse.wheel(0, 120)  # scroll down: one slice back
    page.wait_for_function("i => document.querySelector('#slice-image').dataset.index === String(i)", arg=int(first))
    assert page.input_value("#slice-index") == first
    page.select_option("#slice-plane", "coronal")
    page.wait_for_function("() => document.querySelector('#slice-image').dataset.plane === 'coronal'")
    text = page.inner_text("main")
    for label in ("MD x (eq. 2.4)", "MDE xy (eq. 2.7)", "mean 3D distance", "register", "total", "transform.json"):
        assert label in text, label
    _natural_sizes(page, "figure img[alt='metric per iteration'], figure img[alt='CT mask']")
    page.select_option("#slice-plane", "axial")
    page.wait_for_function("() => document.querySelector('#slice-image').dataset.plane === 'axial'")
    tab.screenshot("pet-ct", height=1500)
    with page.expect_download() as download:
        page.click("#downloads button:text-is('report.json')")
    assert download.value.suggested_filename == "report.json"
    saved = json.loads(Path(download.value.path()).read_text())
    assert saved["validation"] == jobs.pet_job["result"]["report"]["validation"]
    tab.check_clean()


def _canvas_colour_count(page, selector: str, rgb: tuple[int, int, int]) -> int:
    return page.evaluate(
        """([s, rgb]) => { const c = document.querySelector(s); const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
           let n = 0; for (let i = 0; i < d.length; i += 4) if (d[i+3] > 200 && Math.abs(d[i]-rgb[0]) < 40 && Math.abs(d[i+1]-rgb[1]) < 40 && Math.abs(d[i+2]-rgb[2]) < 40) n++;
           return n; }""",
        [selector, list(rgb)],
    )


def test_dsa_mra_click_draws_the_epipolar_line_and_the_mra_point(tab, jobs):
    case = jobs.dsa_case
    tab.login(f"#/jobs/{jobs.dsa_job['id']}")
    page = tab.page
    page.wait_for_selector("#view-0-canvas[data-ready='1']")
    page.wait_for_selector("#view-1-canvas[data-ready='1']")
    _natural_sizes(page, "#views img")
    page.evaluate("document.querySelector('#views').scrollIntoView()")
    box = page.locator("#view-0-canvas").bounding_box()
    height, width = case.views[0].dsa.shape
    u, v = case.views[0].markers_px[0]
    page.mouse.click(box["x"] + (u + 0.5) * box["width"] / width, box["y"] + (v + 0.5) * box["height"] / height)
    page.wait_for_selector("#view-1-canvas[data-epipolar-lines='1']")
    cyan = _canvas_colour_count(page, "#view-1-canvas", (0, 229, 255))
    assert cyan > width / 2  # a line across the view
    # the drawn line passes near the marker's true pixel in view 1
    u1, v1 = np.rint(case.views[1].markers_px[0]).astype(int)
    near = page.evaluate(
        """([u, v]) => { const c = document.querySelector('#view-1-canvas'); const d = c.getContext('2d').getImageData(u - 4, v - 4, 9, 9).data;
           let n = 0; for (let i = 0; i < d.length; i += 4) if (d[i+3] > 200 && d[i] < 60 && d[i+1] > 180 && d[i+2] > 200) n++; return n; }""",
        [int(u1), int(v1)],
    )
    assert near > 0
    page.wait_for_selector("#mip-canvas[data-point='1']")
    assert "MRA point" in page.inner_text("#nav-readout")
    # keyboard: focus view 1, move and press Enter: the line appears in view 0
    page.focus("#view-1-canvas")
    page.keyboard.press("ArrowRight")
    page.keyboard.press("Enter")
    page.wait_for_selector("#view-0-canvas[data-epipolar-lines='1']")
    text = page.inner_text("main")
    for label in ("RMS", "view 0 distance (mm)", "Hybrid Simulated Annealing", "annealing.png"):
        assert label in text, label

    # a click on the vessel (its seed pixel) in view 0, then Shift+click on the same vessel point in view 1:
    # the line in view 1 and the triangulated point, whose residuals are small
    def click(view, pixel, **options):
        canvas = page.locator(f"#view-{view}-canvas")
        size = canvas.bounding_box()
        position = {"x": size["width"] * (pixel[0] + 0.5) / width, "y": size["height"] * (pixel[1] + 0.5) / height}
        canvas.click(position=position, **options)

    click(0, case.dsa_seed_px[0])
    page.wait_for_selector("#view-1-canvas[data-epipolar-lines='1']")
    click(1, case.dsa_seed_px[1], modifiers=["Shift"])
    page.wait_for_selector("#triangulated")
    assert "Triangulated with view 1" in page.inner_text("#triangulated")
    tab.screenshot("dsa-mra", height=1300)
    tab.check_clean()


def _shown_frame(page, selector: str) -> np.ndarray:
    """The RGB pixels an <img> shows, as the browser decoded them (drawn on a canvas at natural size), once the
    source it was last given has loaded (the page sets ``data-frame`` with the source, before the browser decodes it:
    read at once, a new frame's image was still 0 pixels wide in one run)."""
    page.wait_for_function(
        "(s) => { const i = document.querySelector(s); return i.complete && i.naturalWidth > 0; }", arg=selector
    )
    width, height, encoded = page.evaluate(
        """(s) => { const img = document.querySelector(s); const c = document.createElement('canvas');
           c.width = img.naturalWidth; c.height = img.naturalHeight; const ctx = c.getContext('2d');
           ctx.drawImage(img, 0, 0); const b = ctx.getImageData(0, 0, c.width, c.height).data;
           let t = ''; for (let i = 0; i < b.length; i += 0x8000) t += String.fromCharCode(...b.subarray(i, i + 0x8000));
           return [c.width, c.height, btoa(t)]; }""",
        selector,
    )
    return np.frombuffer(base64.b64decode(encoded), dtype=np.uint8).reshape(height, width, 4)[..., :3]


def test_dsa_mra_cine_slider_shows_each_frame_from_the_registered_one(tab, jobs):
    """View 0 is a 3-frame cine: the slider starts at the registered frame, each position shows that
    frame of the stored APNG pixel for pixel, and Play advances the frames until Pause."""
    (entry,) = jobs.dsa_job["result"]["report"]["cine"]
    assert (entry["view"], entry["frames"], entry["registered_frame"]) == (0, 3, CINE_REGISTERED_FRAME)
    with jobs.stack.client() as client:
        stored = client.get(f"/v1/jobs/{jobs.dsa_job['id']}/artifacts/cine_overlay_0.png")
    assert stored.status_code == 200
    with Image.open(io.BytesIO(stored.content)) as cine:
        frames = [np.asarray(frame.convert("RGB")) for frame in ImageSequence.Iterator(cine)]
    assert len(frames) == 3
    tab.login(f"#/jobs/{jobs.dsa_job['id']}")
    page = tab.page
    image = "#cine-0-image"
    page.wait_for_selector(f"{image}[data-frame='{CINE_REGISTERED_FRAME}']")
    assert page.input_value("#cine-0-frame") == str(CINE_REGISTERED_FRAME)
    assert "(registered)" in page.inner_text("#cine-0-label")
    assert np.array_equal(_shown_frame(page, image), frames[CINE_REGISTERED_FRAME])
    page.focus("#cine-0-frame")
    for key, frame in (("ArrowLeft", 0), ("End", 2), ("Home", 0)):
        page.keyboard.press(key)
        page.wait_for_selector(f"{image}[data-frame='{frame}']")
        assert np.array_equal(_shown_frame(page, image), frames[frame]), key
        assert page.input_value("#cine-0-frame") == str(frame)
    page.click("#cine-0-play")
    assert page.get_attribute("#cine-0-play", "aria-pressed") == "true"
    page.wait_for_selector(f"{image}[data-frame='1']")
    page.wait_for_selector(f"{image}[data-frame='2']")
    page.click("#cine-0-play")
    assert page.get_attribute("#cine-0-play", "aria-pressed") == "false"
    assert page.inner_text("#cine-0-play") == "Play"
    page.focus("#cine-0-frame")
    page.keyboard.press("Home")
    page.keyboard.press("ArrowRight")
    page.wait_for_selector(f"{image}[data-frame='1']")
    tab.screenshot("dsa-mra-cine", element="#cine")
    tab.check_clean()


def test_three_view_page_lays_the_reconstruction_onto_mra_slices(tab, jobs):
    """Fig. 8's layer: each plane shows the stored fused slice over the MRA slice; the opacity fades it."""
    job = jobs.three_view_job
    assert job["status"] == "succeeded", job.get("error")
    stored = {}
    with jobs.stack.client() as client:
        for plane in ("axial", "coronal", "sagittal"):
            response = client.get(f"/v1/jobs/{job['id']}/artifacts/reconstruction_fusion_{plane}.png")
            assert response.status_code == 200
            stored[plane] = np.asarray(Image.open(io.BytesIO(response.content)).convert("RGB"))
    tab.login(f"#/jobs/{job['id']}")
    page = tab.page
    page.wait_for_selector("#fig8-fused[data-plane='axial']")
    assert np.array_equal(_shown_frame(page, "#fig8-fused"), stored["axial"])
    for plane in ("sagittal", "coronal"):
        page.select_option("#fig8-plane", plane)
        page.wait_for_selector(f"#fig8-fused[data-plane='{plane}']")
        assert np.array_equal(_shown_frame(page, "#fig8-fused"), stored[plane]), plane
        slice_index = job["result"]["report"]["reconstruction_3d"]["fusion"]["slices"][plane]
        assert f"{plane} MRA slice {slice_index}" in page.inner_text("#fig8-caption")
    assert page.evaluate("getComputedStyle(document.querySelector('#fig8-fused')).opacity") == "1"
    page.focus("#fig8-opacity")
    page.keyboard.press("Home")
    assert page.evaluate("getComputedStyle(document.querySelector('#fig8-fused')).opacity") == "0"
    for _ in range(12):
        page.keyboard.press("ArrowRight")  # 12 steps of 5 %
    assert page.evaluate("getComputedStyle(document.querySelector('#fig8-fused')).opacity") == "0.6"
    tab.screenshot("dsa-mra-fig8", element="#fig8")
    tab.check_clean()


def test_failed_job_shows_its_problem(tab, jobs):
    tab.login(f"#/jobs/{jobs.failed_job['id']}")
    page = tab.page
    page.wait_for_selector(".problem")
    text = page.inner_text(".problem")
    assert "urn:registrar:problem:seed-outside-vessel" in text and "params.mra_seed" in text and "422" in text
    tab.screenshot("failed-job")
    tab.check_clean()


def test_every_control_is_reachable_by_keyboard(tab, jobs):
    tab.login(f"#/jobs/{jobs.pet_job['id']}")
    page = tab.page
    page.wait_for_function("() => document.querySelector('#slice-image')?.naturalWidth > 0")
    page.wait_for_selector("#downloads button")
    wanted = {"slice-viewport", "slice-plane", "slice-layer", "slice-index", "slice-opacity", "api-key"}
    seen, downloads = set(), 0
    page.focus("body")
    for _ in range(80):
        page.keyboard.press("Tab")
        active = page.evaluate(
            "() => [document.activeElement.id, document.activeElement.closest('#downloads') !== null]"
        )
        seen.add(active[0])
        downloads += active[1]
    assert wanted <= seen, wanted - seen
    assert downloads > 0
    tab.check_clean()


def test_usable_on_a_tablet(browser, jobs):
    tab = Page(browser, jobs.stack.base_url, viewport=(820, 1180))
    try:
        for fragment in ("#/", f"#/jobs/{jobs.pet_job['id']}", f"#/jobs/{jobs.dsa_job['id']}"):
            tab.login(fragment)
            tab.page.wait_for_selector("#job-rows tr, #slice-image, #view-0-canvas[data-ready='1']")
            overflow = tab.page.evaluate(
                "() => document.documentElement.scrollWidth - document.documentElement.clientWidth"
            )
            assert overflow <= 0, fragment
        tab.check_clean()
    finally:
        tab.context.close()


def test_job_list_follows_a_running_job_live(tab, jobs):
    """A new job appears queued or running and turns succeeded in place, through its event stream (no reload)."""
    with jobs.stack.client() as client:
        created = client.post(
            "/v1/jobs", json={"pipeline": "pet-ct", "inputs": jobs.pet_job["inputs"], "params": jobs.pet_job["params"]}
        )
        assert created.status_code == 202, created.text
    job_id = created.json()["id"]
    tab.login()
    page = tab.page
    row = f"#job-rows tr[data-job='{job_id}']"
    page.wait_for_selector(row)
    first = page.inner_text(f"{row} .cell-status")
    page.evaluate("window.__sameDocument = true")
    page.wait_for_function(
        "s => document.querySelector(s + ' .cell-status').innerText.includes('succeeded')", arg=row, timeout=600_000
    )
    assert first.strip() in ("queued", "running")
    assert page.evaluate("window.__sameDocument") is True
    assert page.evaluate(f'document.querySelector("{row} progress").value') == 1.0
    tab.check_clean()
