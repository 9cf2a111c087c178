// pet-ct job page: fused planes, checkerboard, the slice browser (slices endpoint; keyboard and wheel),
// CT/PET opacity, the thesis' error metrics, per-stage timings, the metric plot and the masks.
import { blobUrl, getJson } from "./api.js";
import { announce, el, fmt, table } from "./dom.js";
import { stageTable } from "./job.js";

const METRICS = [
  ["MD_x", "MD x (eq. 2.4)"], ["MD_y", "MD y (eq. 2.5)"], ["MD_z", "MD z (eq. 2.6)"], ["MDE_xy", "MDE xy (eq. 2.7)"],
  ["mean_3d_mm", "mean 3D distance"], ["max_3d_mm", "max 3D distance"],
];

function metricsTable(report) {
  const rows = [];
  const registration = report.registration || {};
  if (registration.metric) rows.push([`registration metric (${registration.metric.name})`, fmt(registration.metric.value, 4), ""]);
  const iterations = registration.iterations;
  if (iterations !== undefined) {
    const total = typeof iterations === "object" ? Object.values(iterations).flat().reduce((a, b) => a + Number(b), 0) : iterations;
    rows.push(["iterations", fmt(total), ""]);
  }
  if (registration.registration_seconds !== undefined) rows.push(["registration time", fmt(registration.registration_seconds, 2), "s"]);
  const validation = report.validation || {};
  for (const [key, label] of METRICS) {
    if (validation[key] !== undefined) rows.push([label, fmt(validation[key], 3), "mm"]);
  }
  if (!rows.length) return el("p", { class: "hint" }, "No error metrics: the job was given no validation points.");
  return table([{ label: "Measure" }, { label: "Value", num: true }, { label: "Unit" }], rows, "error metrics");
}

function sliceBrowser(job, info, signal) {
  const base = `/v1/jobs/${encodeURIComponent(job.id)}/slices`;
  const state = { plane: "axial", layer: "fused", index: info.planes.axial.centre, alphaPet: info.alpha_pet };
  const img = el("img", { class: "slice", id: "slice-image", alt: "slice" });
  const viewport = el("div", { class: "viewport", id: "slice-viewport", tabindex: "0", role: "group",
    "aria-label": "slice browser: arrow keys, Page Up/Down, Home/End or the mouse wheel change the slice" }, img);
  const plane = el("select", { id: "slice-plane" }, Object.keys(info.planes).map((p) => el("option", { value: p }, p)));
  const layer = el("select", { id: "slice-layer" }, info.layers.map((l) => el("option", { value: l }, l)));
  const index = el("input", { id: "slice-index", type: "range", min: "0", step: "1" });
  const indexText = el("output", { id: "slice-index-text", for: "slice-index" });
  const opacity = el("input", { id: "slice-opacity", type: "range", min: "0", max: "100", step: "5",
    value: String(Math.round(state.alphaPet * 100)) });
  const opacityText = el("output", { for: "slice-opacity" });

  let pending = null;
  let shownUrl = null;
  const show = async () => {
    const count = info.planes[state.plane].count;
    state.index = Math.max(0, Math.min(count - 1, state.index));
    index.max = String(count - 1);
    index.value = String(state.index);
    indexText.value = `${state.index + 1} / ${count}`;
    opacityText.value = `PET ${opacity.value} % · CT ${100 - Number(opacity.value)} %`;
    opacity.disabled = state.layer !== "fused";
    const query = new URLSearchParams({ layer: state.layer });
    if (state.layer === "fused") query.set("alpha_pet", String(state.alphaPet));
    pending?.abort();
    pending = new AbortController();
    const mine = pending;
    signal.addEventListener("abort", () => mine.abort(), { once: true });
    try {
      const url = await blobUrl(`${base}/${state.plane}/${state.index}?${query}`, mine.signal);
      if (shownUrl) URL.revokeObjectURL(shownUrl);
      shownUrl = url;
      img.src = url;
      img.alt = `${state.layer} ${state.plane} slice ${state.index}`;
      img.dataset.index = String(state.index);
      img.dataset.plane = state.plane;
    } catch (error) {
      if (error.name !== "AbortError") announce(`slice failed: ${error.message}`);
    }
  };
  const step = (delta) => { state.index += delta; show(); };
  plane.addEventListener("change", () => { state.plane = plane.value; state.index = info.planes[state.plane].centre; show(); });
  layer.addEventListener("change", () => { state.layer = layer.value; show(); });
  index.addEventListener("input", () => { state.index = Number(index.value); show(); });
  opacity.addEventListener("input", () => { state.alphaPet = Number(opacity.value) / 100; show(); });
  viewport.addEventListener("keydown", (event) => {
    const count = info.planes[state.plane].count;
    const moves = { ArrowUp: 1, ArrowRight: 1, ArrowDown: -1, ArrowLeft: -1, PageUp: 10, PageDown: -10 };
    if (event.key in moves) step(moves[event.key]);
    else if (event.key === "Home") { state.index = 0; show(); }
    else if (event.key === "End") { state.index = count - 1; show(); }
    else return;
    event.preventDefault();
  });
  viewport.addEventListener("wheel", (event) => { event.preventDefault(); step(event.deltaY < 0 ? 1 : -1); }, { passive: false });
  show();
  return el("div", { class: "browser" },
    el("figure", {}, viewport, el("figcaption", {}, "Radiological orientation: patient right on the image left; square pixels.")),
    el("div", { class: "controls" },
      el("label", {}, "Plane", plane), el("label", {}, "Layer", layer),
      el("label", {}, "Slice ", indexText, index),
      el("label", {}, "Opacity CT ↔ PET ", opacityText, opacity),
      el("p", { class: "hint" }, "Focus the image, then use ↑/↓, Page Up/Down, Home/End or the mouse wheel.")));
}

export async function showPetCt(main, job, kit, signal) {
  const report = job.result.report || {};
  main.append(
    el("h2", {}, "Fused images"),
    el("div", { class: "grid", id: "fused-images" },
      ["axial", "coronal", "sagittal"].map((p) => kit.figure(`fusion_${p}.png`, `fusion, ${p}`)),
      kit.figure("checkerboard_axial.png", "checkerboard CT / PET, axial")),
    kit.figure("fusion_montage.png", "axial montage") || "");
  const info = await getJson(`/v1/jobs/${encodeURIComponent(job.id)}/slices`);
  main.append(el("h2", {}, "Slice browser"), sliceBrowser(job, info, signal));
  main.append(
    el("h2", {}, "Error metrics"), metricsTable(report),
    el("h2", {}, "Time per stage"), stageTable(report.stage_seconds),
    el("h2", {}, "Transform (fixed CT → moving PET, LPS mm)"),
    table(["", "", "", ""].map(() => ({ label: "", num: true })), job.result.transform.matrix.map((r) => r.map((v) => fmt(v, 5))), "matrix"),
    el("h2", {}, "Metric plot and masks"),
    el("div", { class: "grid" },
      kit.figure("metric_plot.png", "metric per iteration", "plot"),
      kit.figure("mask_ct.png", "CT mask"), kit.figure("mask_pet.png", "PET mask")));
}
