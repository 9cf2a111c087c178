// dsa-mra job page: every view's DSA with its virtual-DSA overlay and vessel contours (opacity control),
// click or keyboard navigation between views (epipolar lines) and into the MRA (its point on the MIP),
// the annealing and Table-1 plots, markers and their re-projection distances; for a multi-frame DSA the
// cine overlay with a frame slider and Play/Pause, starting at the registered frame; with ≥ 3 views the
// 3D reconstruction on MRA slices (the paper's Fig. 8) with plane and opacity controls.
import { blobUrl, getBytes, postJson } from "./api.js";
import { apngFrames } from "./apng.js";
import { announce, el, fmt, table } from "./dom.js";
import { stageTable } from "./job.js";

const COLOURS = { line: "#00e5ff", click: "#ffd60a", mra: "#ff4dd2", match: "#7CFC00", marker: "#ffb000" };

/** Canvas pixel of image pixel (u, v): pixel centres are at integers, canvas pixels span [k, k + 1). */
const toCanvas = (u, v) => [u + 0.5, v + 0.5];

function drawCross(ctx, u, v, colour, size) {
  const [x, y] = toCanvas(u, v);
  ctx.strokeStyle = colour;
  ctx.lineWidth = Math.max(1.5, size / 4);
  ctx.beginPath();
  ctx.moveTo(x - size, y); ctx.lineTo(x + size, y);
  ctx.moveTo(x, y - size); ctx.lineTo(x, y + size);
  ctx.stroke();
}

function drawCircle(ctx, u, v, colour, radius) {
  const [x, y] = toCanvas(u, v);
  ctx.strokeStyle = colour;
  ctx.lineWidth = Math.max(1.5, radius / 3);
  ctx.beginPath();
  ctx.arc(x, y, radius, 0, 2 * Math.PI);
  ctx.stroke();
}

/** The segment of a·u + b·v + c = 0 inside a width × height image, in image pixels; null when it misses. */
export function clipLine({ a, b, c }, width, height) {
  const points = [];
  const lo = -0.5;
  const [hu, hv] = [width - 0.5, height - 0.5];
  if (Math.abs(b) > 1e-12) for (const u of [lo, hu]) { const v = -(a * u + c) / b; if (v >= lo && v <= hv) points.push([u, v]); }
  if (Math.abs(a) > 1e-12) for (const v of [lo, hv]) { const u = -(b * v + c) / a; if (u >= lo && u <= hu) points.push([u, v]); }
  return points.length >= 2 ? [points[0], points[points.length - 1]] : null;
}

class ViewPanel {
  constructor(index, kit, markersPx, opacityInput, onPick) {
    this.index = index;
    this.markers = markersPx || [];
    this.cursor = null;
    this.marks = { click: null, match: null, mra: null, line: null };
    this.base = kit.image(`vessel_contour_${index}.png`, `DSA view ${index} with the region-grown selection (green) and the projected vessel (red)`);
    this.over = kit.image(`virtual_dsa_overlay_${index}.png`, `virtual DSA overlay, view ${index}`, { class: "over" });
    this.canvas = el("canvas", { id: `view-${index}-canvas`, tabindex: "0", width: "1", height: "1",
      "aria-label": `DSA view ${index}: click a pixel, or move with the arrow keys and press Enter; Shift+click or M sets the match for triangulation` });
    const setOpacity = () => { this.over.style.opacity = String(Number(opacityInput.value) / 100); };
    opacityInput.addEventListener("input", setOpacity);
    setOpacity();
    this.base.addEventListener("load", () => {
      this.canvas.width = this.base.naturalWidth;
      this.canvas.height = this.base.naturalHeight;
      this.cursor = [(this.canvas.width - 1) / 2, (this.canvas.height - 1) / 2];
      this.canvas.dataset.ready = "1";
      this.draw();
    });
    this.canvas.addEventListener("click", (event) => {
      const rect = this.canvas.getBoundingClientRect();
      const u = (event.clientX - rect.left) * (this.canvas.width / rect.width) - 0.5;
      const v = (event.clientY - rect.top) * (this.canvas.height / rect.height) - 0.5;
      this.cursor = [u, v];
      onPick(this.index, [u, v], event.shiftKey);
    });
    this.canvas.addEventListener("keydown", (event) => {
      if (!this.cursor) return;
      const step = event.shiftKey ? 10 : 1;
      const moves = { ArrowLeft: [-step, 0], ArrowRight: [step, 0], ArrowUp: [0, -step], ArrowDown: [0, step] };
      if (event.key in moves) {
        this.cursor = [
          Math.max(0, Math.min(this.canvas.width - 1, this.cursor[0] + moves[event.key][0])),
          Math.max(0, Math.min(this.canvas.height - 1, this.cursor[1] + moves[event.key][1])),
        ];
        this.draw();
      } else if (event.key === "Enter" || event.key === " ") onPick(this.index, this.cursor, false);
      else if (event.key === "m" || event.key === "M") onPick(this.index, this.cursor, true);
      else return;
      event.preventDefault();
    });
    this.canvas.addEventListener("focus", () => this.draw());
    this.canvas.addEventListener("blur", () => this.draw());
    this.figure = el("figure", {},
      el("div", { class: "stack" }, this.base, this.over, this.canvas),
      el("figcaption", {}, `View ${index}: green selection, red projected vessel, red tint virtual DSA; cyan epipolar line, magenta MRA point, amber markers.`));
  }

  draw() {
    const { width, height } = this.canvas;
    const ctx = this.canvas.getContext("2d");
    ctx.clearRect(0, 0, width, height);
    const size = Math.max(4, width / 60);
    for (const [u, v] of this.markers) drawCircle(ctx, u, v, COLOURS.marker, size / 2);
    const lines = this.marks.line ? [this.marks.line] : [];
    for (const line of lines) {
      const segment = clipLine(line, width, height);
      if (!segment) continue;
      ctx.strokeStyle = COLOURS.line;
      ctx.lineWidth = Math.max(1.5, width / 250);
      ctx.beginPath();
      ctx.moveTo(...toCanvas(...segment[0]));
      ctx.lineTo(...toCanvas(...segment[1]));
      ctx.stroke();
    }
    this.canvas.dataset.epipolarLines = String(lines.length);
    if (this.marks.mra) drawCircle(ctx, ...this.marks.mra, COLOURS.mra, size);
    if (this.marks.click) drawCross(ctx, ...this.marks.click, COLOURS.click, size);
    if (this.marks.match) drawCross(ctx, ...this.marks.match, COLOURS.match, size);
    if (document.activeElement === this.canvas && this.cursor) drawCross(ctx, ...this.cursor, "#ffffff", size / 2);
  }
}

/** The cine overlay of one view (`entry` of report.cine): its frames by slider, or played at their delay. */
function cinePanel(entry, kit, signal) {
  const v = entry.view;
  const last = entry.frames - 1;
  const image = el("img", { id: `cine-${v}-image`, alt: `cine overlay of view ${v}: the virtual DSA over every frame` });
  const slider = el("input", { id: `cine-${v}-frame`, type: "range", min: "0", max: String(last), step: "1",
    value: String(entry.registered_frame), "aria-label": `frame of view ${v}'s cine`, disabled: "" });
  const play = el("button", { type: "button", id: `cine-${v}-play`, "aria-pressed": "false", disabled: "" }, "Play");
  const label = el("output", { id: `cine-${v}-label`, for: `cine-${v}-frame` }, "loading…");
  let urls = [];
  let timer = null;
  const show = (k) => {
    image.src = urls[k].url;
    image.dataset.frame = String(k);
    slider.value = String(k);
    label.textContent = `frame ${k} of 0–${last}${k === entry.registered_frame ? " (registered)" : ""}`;
  };
  const stop = () => { clearTimeout(timer); timer = null; play.textContent = "Play"; play.setAttribute("aria-pressed", "false"); };
  const step = () => {
    const next = (Number(slider.value) + 1) % urls.length;
    show(next);
    timer = setTimeout(step, urls[next].delayMs);
  };
  slider.addEventListener("input", () => show(Number(slider.value)));
  play.addEventListener("click", () => {
    if (timer) { stop(); return; }
    play.textContent = "Pause";
    play.setAttribute("aria-pressed", "true");
    timer = setTimeout(step, urls[Number(slider.value)].delayMs);
  });
  signal?.addEventListener("abort", () => { stop(); for (const { url } of urls) URL.revokeObjectURL(url); });
  getBytes(kit.url(entry.artifact), signal).then((buffer) => {
    urls = apngFrames(buffer).map(({ blob, delayMs }) => ({ url: URL.createObjectURL(blob), delayMs }));
    slider.removeAttribute("disabled");
    play.removeAttribute("disabled");
    show(entry.registered_frame);
  }).catch((error) => { if (!signal?.aborted) label.textContent = `could not load the cine: ${error.message}`; });
  return el("figure", { class: "cine", id: `cine-${v}` },
    el("div", { class: "stack" }, image),
    el("div", { class: "controls" }, play, slider, label),
    el("figcaption", {}, `View ${v}: the virtual DSA (red) over each of its ${entry.frames} frames, ${entry.frame_ms} ms per frame.`));
}

const PLANES = ["axial", "coronal", "sagittal"];

/** Fig. 8: the reconstruction painted on an MRA slice (fused) over the MRA-only slice, per plane; null without it. */
function reconstructionLayer(report, kit, signal) {
  if (!kit.names.has("reconstruction_fusion_axial.png")) return null;
  const fusion = report.reconstruction_3d?.fusion || {};
  const plane = el("select", { id: "fig8-plane" }, PLANES.map((p) => el("option", { value: p }, p)));
  const opacity = el("input", { id: "fig8-opacity", type: "range", min: "0", max: "100", step: "5", value: "100" });
  const base = el("img", { id: "fig8-mra", class: "pixelated", alt: "MRA slice" });
  const over = el("img", { id: "fig8-fused", class: "over pixelated", alt: "the 3D reconstruction on the MRA slice" });
  const caption = el("figcaption", { id: "fig8-caption" });
  const cache = new Map();
  const load = (name) => {
    if (!cache.has(name)) cache.set(name, blobUrl(kit.url(name), signal));
    return cache.get(name);
  };
  const show = async () => {
    const p = plane.value;
    delete over.dataset.plane;
    try {
      const [mra, fused] = await Promise.all([load(`reconstruction_mra_${p}.png`), load(`reconstruction_fusion_${p}.png`)]);
      if (plane.value !== p) return;
      await Promise.all([[base, mra], [over, fused]].map(([img, src]) => {
        if (img.src === src && img.complete) return null;
        img.src = src;
        return img.decode();
      }));
      over.dataset.plane = p;
      caption.textContent = `${p} MRA slice ${fusion.slices?.[p] ?? "?"} (radiological orientation) with the space-carved reconstruction in amber.`;
    } catch (error) {
      if (!signal?.aborted) caption.textContent = `could not load the ${p} slice: ${error.message}`;
    }
  };
  const setOpacity = () => { over.style.opacity = String(Number(opacity.value) / 100); };
  plane.addEventListener("change", show);
  opacity.addEventListener("input", setOpacity);
  setOpacity();
  show();
  return el("section", { id: "fig8" },
    el("h2", {}, "3D reconstruction on the MRA (Fig. 8)"),
    el("div", { class: "controls" },
      el("label", { for: "fig8-plane" }, "Plane"), plane,
      el("label", { for: "fig8-opacity" }, "Reconstruction opacity"), opacity),
    el("figure", { class: "fig8" }, el("div", { class: "stack" }, base, over), caption));
}

function markersTable(markers) {
  if (!markers) return el("p", { class: "hint" }, "No markers were given to this job.");
  const distances = markers.distances_mm || [];
  const n = distances[0]?.length || 0;
  const rows = Array.from({ length: n }, (_, m) => [String(m), ...distances.map((view) => fmt(view[m], 3))]);
  return el("div", {},
    table([{ label: "Marker" }, ...distances.map((_, k) => ({ label: `view ${k} distance (mm)`, num: true }))], rows, "marker re-projection distances"),
    el("p", {}, `RMS ${fmt(markers.rms_mm, 3)} mm — `, el("strong", {}, markers.success ? "success" : "no success"),
      ` (threshold ${fmt(markers.success_threshold_mm, 1)} mm)`));
}

function evaluationTable(evaluation) {
  if (!evaluation?.levels) return null;
  return table(
    [{ label: "Level" }, { label: "δZ (mm)", num: true }, { label: "angle (°)", num: true }, { label: "starts", num: true },
      { label: "success rate", num: true }, { label: "mean RMS of successes (mm)", num: true }],
    evaluation.levels.map((l) => [String(l.level), fmt(l.dz_mm, 1), fmt(l.angle_deg, 1), fmt(l.starts), fmt(l.success_rate, 2), fmt(l.mean_rms_success_mm, 3)]),
    "Table 1 evaluation");
}

export async function showDsaMra(main, job, kit, signal) {
  const report = job.result.report || {};
  const nViews = job.result.views.length;
  const markersPx = job.params?.markers?.dsa_px || [];
  const opacity = el("input", { id: "overlay-opacity", type: "range", min: "0", max: "100", step: "5", value: "60" });
  const readout = el("div", { class: "readout", id: "nav-readout", "aria-live": "polite" },
    "Click a pixel of a view (or focus a view, move with the arrow keys and press Enter) to see its epipolar line in the other views and its MRA point. Shift+click (or M) on another view sets the matching pixel for triangulation.");
  const state = { view: null, pixel: null, match: null };
  const panels = [];
  const mipImage = kit.image("mip_selection.png", "MRA maximum intensity projection with the selection", { class: "pixelated" });
  const mipCanvas = el("canvas", { id: "mip-canvas", width: "1", height: "1", "aria-hidden": "true" });
  let mipPoint = null;
  const drawMip = () => {
    const ctx = mipCanvas.getContext("2d");
    ctx.clearRect(0, 0, mipCanvas.width, mipCanvas.height);
    if (mipPoint) drawCircle(ctx, ...mipPoint, COLOURS.mra, Math.max(3, mipCanvas.width / 40));
    mipCanvas.dataset.point = mipPoint ? "1" : "0";
  };
  mipImage.addEventListener("load", () => { mipCanvas.width = mipImage.naturalWidth; mipCanvas.height = mipImage.naturalHeight; drawMip(); });

  const navigate = async () => {
    const body = { view: state.view, point_px: state.pixel };
    if (state.match) Object.assign(body, { match_view: state.match.view, match_px: state.match.pixel });
    let answer;
    try {
      answer = await postJson(`/v1/jobs/${encodeURIComponent(job.id)}/navigate`, body);
    } catch (error) {
      readout.replaceChildren(el("p", { class: "error-line" }, `Navigation failed: ${error.message}`));
      return;
    }
    for (const panel of panels) {
      panel.marks.click = panel.index === state.view ? state.pixel : null;
      panel.marks.match = state.match && panel.index === state.match.view ? state.match.pixel : null;
      const line = answer.epipolar_lines.find((l) => l.view === panel.index);
      panel.marks.line = line || null;
      const projected = answer.mra_point_px?.find((p) => p.view === panel.index);
      panel.marks.mra = projected ? [projected.u, projected.v] : null;
      panel.draw();
    }
    mipPoint = answer.mra_point_mip_px || null;
    drawMip();
    const mm = (p) => (p ? `(${p.map((x) => fmt(x, 1)).join(", ")}) mm` : "—");
    readout.replaceChildren(el("div", {},
      el("p", {}, `View ${state.view} pixel [u, v] = [${fmt(state.pixel[0], 1)}, ${fmt(state.pixel[1], 1)}]`),
      el("p", {}, `MRA point (most intense voxel along the ray, LPS): ${mm(answer.mra_point_mm)}`,
        answer.mra_point_index ? ` · voxel (${answer.mra_point_index.map((x) => fmt(x, 1)).join(", ")})` : ""),
      answer.epipolar_lines.map((l) => el("p", {}, `Epipolar line in view ${l.view}: ${fmt(l.a, 4)}·u + ${fmt(l.b, 4)}·v + ${fmt(l.c, 2)} = 0`)),
      answer.triangulated_mm
        ? el("p", { id: "triangulated" }, `Triangulated with view ${state.match.view} [${state.match.pixel.map((x) => fmt(x, 1)).join(", ")}]: `,
          `${mm(answer.triangulated_mm)}, re-projection residuals ${answer.residual_px.map((r) => fmt(r, 2)).join(" / ")} px`)
        : null));
    announce("navigation updated");
  };

  const pick = (view, pixel, asMatch) => {
    if (asMatch && state.view !== null && view !== state.view) state.match = { view, pixel };
    else { state.view = view; state.pixel = pixel; state.match = null; }
    navigate();
  };
  for (let k = 0; k < nViews; k += 1) panels.push(new ViewPanel(k, kit, markersPx[k], opacity, pick));

  main.append(
    el("h2", {}, "Views"),
    el("div", { class: "controls" }, el("label", { for: "overlay-opacity" }, "Virtual DSA overlay opacity"), opacity),
    el("div", { class: "views", id: "views" }, panels.map((p) => p.figure),
      el("figure", {}, el("div", { class: "stack" }, mipImage, mipCanvas), el("figcaption", {}, "MRA MIP with the selection (green); magenta: the MRA point."))),
    readout,
    report.cine?.length ? el("section", { id: "cine" }, el("h2", {}, "Cine"),
      el("div", { class: "views" }, report.cine.map((entry) => cinePanel(entry, kit, signal)))) : "",
    reconstructionLayer(report, kit, signal) || "",
    el("h2", {}, "Markers"), markersTable(report.markers),
    el("h2", {}, "Plots"),
    el("div", { class: "grid" }, kit.figure("annealing.png", "Hybrid Simulated Annealing: energy per evaluation", "plot"),
      kit.figure("evaluation_plot.png", "Table 1 evaluation", "plot")),
    evaluationTable(report.evaluation) || "",
    el("h2", {}, "Time per stage"), stageTable(report.stage_seconds),
    el("h2", {}, "Per view"),
    table([{ label: "View" }, { label: "energy", num: true }, { label: "selection pixels", num: true }, { label: "frame", num: true }],
      job.result.views.map((v, k) => [String(k), fmt(v.energy), fmt(v.dsa_mask_pixels), fmt(v.frame)]), "views"));
}
