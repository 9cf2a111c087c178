// The API as the viewer uses it: bearer key from sessionStorage, problem documents as errors,
// images as blob: URLs (an <img> cannot send a header) and Server-Sent Events read through fetch.
const KEY = "registrar.apiKey";

export const keyStore = {
  get: () => sessionStorage.getItem(KEY),
  set: (key) => sessionStorage.setItem(KEY, key),
  clear: () => sessionStorage.removeItem(KEY),
};

/** A failed request; `problem` is the RFC 9457 document when the API sent one. */
export class ApiError extends Error {
  constructor(status, problem) {
    super(problem?.detail || `HTTP ${status}`);
    this.status = status;
    this.problem = problem;
  }
}

function headers(extra = {}) {
  const key = keyStore.get();
  return key ? { Authorization: `Bearer ${key}`, ...extra } : extra;
}

async function request(path, options = {}) {
  const response = await fetch(path, { ...options, headers: headers(options.headers), credentials: "omit" });
  if (!response.ok) {
    let problem = null;
    try { problem = await response.json(); } catch { /* not JSON */ }
    throw new ApiError(response.status, problem);
  }
  return response;
}

export async function getJson(path) {
  return (await request(path)).json();
}

export async function postJson(path, body) {
  const response = await request(path, {
    method: "POST", body: JSON.stringify(body), headers: { "Content-Type": "application/json" },
  });
  return response.json();
}

/** An object URL of the file at `path` (revoke it when the image goes away). */
export async function blobUrl(path, signal) {
  const response = await request(path, { signal });
  return URL.createObjectURL(await response.blob());
}

/** The bytes of the file at `path`, as an ArrayBuffer. */
export async function getBytes(path, signal) {
  return (await request(path, { signal })).arrayBuffer();
}

/** Save the file at `path` under `name` (a download the browser can show). */
export async function download(path, name) {
  const url = await blobUrl(path);
  const link = document.createElement("a");
  link.href = url;
  link.download = name;
  document.body.append(link);
  link.click();
  link.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10_000);
}

/** Call `onEvent(data)` for every `update` event of a job's SSE stream until the job is final or `signal` aborts.
 *
 * A stream the server ends before that (it lasts at most REGISTRAR_SSE_MAX_DURATION_S) is resumed with
 * `Last-Event-ID`; after the final event the server answers that with 204, which ends the loop. */
export async function followJob(jobId, onEvent, signal) {
  let lastId = null;
  for (;;) {
    const extra = lastId ? { Accept: "text/event-stream", "Last-Event-ID": lastId } : { Accept: "text/event-stream" };
    const response = await request(`/v1/jobs/${encodeURIComponent(jobId)}/events`, { signal, headers: extra });
    if (response.status === 204) return;
    const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
    let buffer = "";
    for (;;) {
      const { value, done } = await reader.read();
      if (done) break;
      buffer += value;
      let end;
      while ((end = buffer.indexOf("\n\n")) >= 0) {
        const lines = buffer.slice(0, end).split("\n");
        buffer = buffer.slice(end + 2);
        const id = lines.find((l) => l.startsWith("id:"));
        if (id) lastId = id.slice(3).trim();
        const data = lines.filter((l) => l.startsWith("data:")).map((l) => l.slice(5).trim()).join("\n");
        if (data) onEvent(JSON.parse(data));
      }
    }
  }
}
