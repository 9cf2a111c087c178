// One job: its header, live progress while it runs, its problem when it failed, its pipeline's page when it succeeded.
import { blobUrl, download, followJob, getJson } from "./api.js";
import { el, fmt, problemBlock, statusBadge, table } from "./dom.js";
import { showDsaMra } from "./dsamra.js";
import { showPetCt } from "./petct.js";

const FINAL = new Set(["succeeded", "failed", "cancelled"]);

/** Helpers a pipeline page gets: artifact names, images from artifacts, common sections. */
export function artifactKit(job, artifacts, signal) {
  const names = new Set(artifacts.map((a) => a.name));
  const url = (name) => `/v1/jobs/${encodeURIComponent(job.id)}/artifacts/${encodeURIComponent(name)}`;
  const image = (name, alt, extra = {}) => {
    const img = el("img", { alt, ...extra });
    blobUrl(url(name), signal).then((src) => { img.src = src; }).catch(() => { img.alt = `${alt} (could not load)`; });
    return img;
  };
  const figure = (name, caption, cls) => names.has(name)
    ? el("figure", { class: cls }, image(name, caption), el("figcaption", {}, caption)) : null;
  return { names, url, image, figure };
}

export function stageTable(stageSeconds) {
  const entries = Object.entries(stageSeconds || {});
  if (!entries.length) return el("p", { class: "hint" }, "No stage timings recorded.");
  const total = entries.reduce((sum, [, s]) => sum + s, 0);
  return table([{ label: "Stage" }, { label: "Seconds", num: true }],
    [...entries.map(([stage, seconds]) => [stage, fmt(seconds, 2)]), ["total", fmt(total, 2)]], "time per stage");
}

export function downloads(job, artifacts) {
  return el("ul", { class: "downloads", id: "downloads" }, artifacts.map((a) => el("li", {},
    el("button", { type: "button", class: "link", onclick: () => download(a.url, a.name) }, a.name),
    el("span", { class: "hint" }, ` ${a.media_type}, ${(a.size / 1024).toFixed(1)} KiB`))));
}

function header(job) {
  const progress = el("span", { id: "job-progress" },
    el("progress", { max: "1", value: String(job.progress?.fraction ?? 0), "aria-label": "progress" }), " ", job.progress?.stage || "");
  return el("div", {},
    el("p", {}, el("a", { href: "#/" }, "← all jobs")),
    el("h1", {}, `${job.pipeline} job `, el("code", {}, job.id)),
    el("p", { id: "job-summary" }, statusBadge(job.status), " ",
      FINAL.has(job.status) ? "" : progress,
      ` created ${new Date(job.created_at).toLocaleString()}`,
      job.finished_at ? `, finished ${new Date(job.finished_at).toLocaleString()}` : ""));
}

export async function showJob(main, jobId, signal) {
  const path = `/v1/jobs/${encodeURIComponent(jobId)}`;
  const job = await getJson(path);
  main.append(header(job));
  if (!FINAL.has(job.status)) {
    await followJob(job.id, (update) => {
      const bar = main.querySelector("#job-progress");
      if (bar) bar.replaceChildren(el("progress", { max: "1", value: String(update.progress.fraction), "aria-label": "progress" }),
        " ", update.progress.stage);
    }, signal);
    if (!signal.aborted) window.dispatchEvent(new HashChangeEvent("hashchange"));
    return;
  }
  if (job.status === "failed") {
    main.append(problemBlock(job.error));
    return;
  }
  if (job.status === "cancelled") {
    main.append(el("p", { class: "notice" }, "This job was cancelled."));
    return;
  }
  const artifacts = (await getJson(`${path}/artifacts`)).data;
  const kit = artifactKit(job, artifacts, signal);
  if (job.pipeline === "pet-ct") await showPetCt(main, job, kit, signal);
  else if (job.pipeline === "dsa-mra") await showDsaMra(main, job, kit, signal);
  main.append(el("h2", {}, "Downloads"), downloads(job, artifacts));
}
