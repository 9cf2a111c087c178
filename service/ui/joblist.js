// The job list: newest first, filters by pipeline and status, live progress by SSE, pages by cursor.
import { followJob, getJson } from "./api.js";
import { announce, el, statusBadge } from "./dom.js";

const FINAL = new Set(["succeeded", "failed", "cancelled"]);
const MAX_STREAMS = 4; // the browser allows ~6 connections to one host: keep some for everything else

function progressCell(job) {
  const fraction = job.progress?.fraction ?? 0;
  return el("span", {}, el("progress", { max: "1", value: String(fraction), "aria-label": `progress ${Math.round(fraction * 100)} %` }),
    " ", job.progress?.stage || "");
}

function row(job) {
  return el("tr", { "data-job": job.id },
    el("td", {}, new Date(job.created_at).toLocaleString()),
    el("td", {}, job.pipeline),
    el("td", { class: "cell-status" }, statusBadge(job.status)),
    el("td", { class: "cell-progress" }, progressCell(job)),
    el("td", {}, el("a", { href: `#/jobs/${encodeURIComponent(job.id)}` }, job.id.slice(0, 8), el("span", { class: "visually-hidden" }, ` ${job.pipeline} job ${job.id}`))));
}

export async function showJobList(main, signal) {
  const params = new URLSearchParams(location.hash.split("?")[1] || "");
  const pipeline = el("select", { id: "filter-pipeline", name: "pipeline" },
    ["", "pet-ct", "dsa-mra"].map((p) => el("option", { value: p, selected: params.get("pipeline") === p }, p || "all")));
  const status = el("select", { id: "filter-status", name: "status" },
    ["", "queued", "running", "succeeded", "failed", "cancelled"].map((s) => el("option", { value: s, selected: params.get("status") === s }, s || "all")));
  const apply = () => {
    const query = new URLSearchParams();
    if (pipeline.value) query.set("pipeline", pipeline.value);
    if (status.value) query.set("status", status.value);
    location.hash = `#/?${query}`;
  };
  pipeline.addEventListener("change", apply);
  status.addEventListener("change", apply);
  const body = el("tbody", { id: "job-rows" });
  const more = el("button", { type: "button", id: "more-jobs", hidden: true }, "Load more");
  main.append(
    el("h1", {}, "Jobs"),
    el("div", { class: "filters" }, el("label", {}, "Pipeline", pipeline), el("label", {}, "Status", status),
      el("button", { type: "button", onclick: () => window.dispatchEvent(new HashChangeEvent("hashchange")) }, "Refresh")),
    el("div", { class: "table-wrap" }, el("table", { id: "job-table" },
      el("thead", {}, el("tr", {}, ["Created", "Pipeline", "Status", "Progress", "Job"].map((h) => el("th", { scope: "col" }, h)))),
      body)),
    more);

  let streams = 0;
  const follow = (job, tr) => {
    if (FINAL.has(job.status) || streams >= MAX_STREAMS) return;
    streams += 1;
    followJob(job.id, (update) => {
      tr.querySelector(".cell-status").replaceChildren(statusBadge(update.status));
      tr.querySelector(".cell-progress").replaceChildren(progressCell(update));
      if (FINAL.has(update.status)) announce(`job ${update.id.slice(0, 8)} ${update.status}`);
    }, signal).catch(() => {}).finally(() => { streams -= 1; });
  };

  let cursor = null;
  const load = async () => {
    const query = new URLSearchParams({ limit: "25" });
    for (const [name, select] of [["pipeline", pipeline], ["status", status]]) if (select.value) query.set(name, select.value);
    if (cursor) query.set("cursor", cursor);
    const page = await getJson(`/v1/jobs?${query}`);
    for (const job of page.data) {
      const tr = row(job);
      body.append(tr);
      follow(job, tr);
    }
    if (!body.children.length) body.append(el("tr", {}, el("td", { colspan: "5" }, "No jobs yet.")));
    cursor = page.next_cursor;
    more.hidden = !cursor;
    announce(`${body.children.length} jobs shown`);
  };
  more.addEventListener("click", () => load());
  await load();
}
