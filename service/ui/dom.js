// Small DOM helpers: elements from tags and children (text is always set as text, never as HTML).
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [name, value] of Object.entries(attrs)) {
    if (value === undefined || value === null || value === false) continue;
    if (name.startsWith("on")) node.addEventListener(name.slice(2), value);
    else if (name === "class") node.className = value;
    else node.setAttribute(name, value === true ? "" : value);
  }
  for (const child of children.flat()) {
    if (child === null || child === undefined || child === false) continue;
    node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return node;
}

export function fmt(value, digits = 3) {
  if (typeof value !== "number") return value === undefined || value === null ? "—" : String(value);
  return Number.isInteger(value) ? String(value) : value.toFixed(digits);
}

export function statusBadge(status) {
  return el("span", { class: `status status-${status}` }, status);
}

export function announce(text) {
  document.getElementById("status").textContent = text;
}

/** A table: `columns` [{label, num?}], `rows` arrays of cells. */
export function table(columns, rows, caption) {
  return el("div", { class: "table-wrap" }, el("table", {},
    caption ? el("caption", { class: "visually-hidden" }, caption) : null,
    el("thead", {}, el("tr", {}, columns.map((c) => el("th", { scope: "col", class: c.num ? "num" : null }, c.label)))),
    el("tbody", {}, rows.map((row) => el("tr", {}, row.map((cell, i) => el("td", { class: columns[i]?.num ? "num" : null }, cell)))))));
}

/** A problem document (RFC 9457) laid out for reading. */
export function problemBlock(problem, heading = "The job failed") {
  const errors = problem?.errors || [];
  return el("section", { class: "problem", "aria-labelledby": "problem-title" },
    el("h2", { id: "problem-title" }, `${heading}: ${problem?.title || "error"} (${problem?.status ?? "?"})`),
    el("p", {}, problem?.detail || "no detail given"),
    el("p", { class: "hint" }, "Problem type: ", el("code", {}, problem?.type || "—")),
    errors.length ? table([{ label: "Field" }, { label: "Reason" }], errors.map((e) => [e.field ?? "—", e.reason ?? "—"]), "problem fields") : null);
}
