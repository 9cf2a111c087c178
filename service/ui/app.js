// Entry point: the API key form and hash routes  #/ (job list)  and  #/jobs/<id> (one job).
import { ApiError, keyStore } from "./api.js";
import { el, problemBlock } from "./dom.js";
import { showJob } from "./job.js";
import { showJobList } from "./joblist.js";

const main = document.getElementById("main");
let current = null; // AbortController of the page on screen (its streams and image loads)

function render() {
  current?.abort();
  current = new AbortController();
  const signal = current.signal;
  main.replaceChildren();
  if (!keyStore.get()) {
    main.append(el("p", { class: "notice" },
      "Paste an API key above to see your jobs. It stays in this tab only (sessionStorage) and is sent as a bearer header."));
    return;
  }
  const match = location.hash.match(/^#\/jobs\/([^/?#]+)/);
  const page = match ? showJob(main, decodeURIComponent(match[1]), signal) : showJobList(main, signal);
  page.catch((error) => {
    if (signal.aborted || error.name === "AbortError") return;
    main.append(error instanceof ApiError && error.problem
      ? problemBlock(error.problem, error.status === 401 ? "The API key was refused" : "The request failed")
      : el("p", { class: "error-line" }, String(error)));
  });
}

const form = document.getElementById("key-form");
const input = document.getElementById("api-key");
form.addEventListener("submit", (event) => {
  event.preventDefault();
  const key = input.value.trim();
  if (key) keyStore.set(key);
  input.value = "";
  input.placeholder = key ? "key set for this tab" : "paste your key";
  render();
});
document.getElementById("forget-key").addEventListener("click", () => {
  keyStore.clear();
  input.placeholder = "paste your key";
  render();
});
if (keyStore.get()) input.placeholder = "key set for this tab";
window.addEventListener("hashchange", render);
render();
