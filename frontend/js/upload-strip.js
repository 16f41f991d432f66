// The strip at the foot of every screen for uploads that go on after their screen was
// left: one line per project, with its progress and a link back to the upload screen.

import { h, progressBar } from "./ui.js";

const FINISHED_MS = 8000;
const lines = new Map(); // project id -> {row, text, bar, timer}

function strip() {
  let el = document.getElementById("upload-strip");
  if (!el) {
    el = h("section", { class: "upload-strip", id: "upload-strip", "aria-label": "Uploads going on in the background" });
    document.body.append(el);
  }
  return el;
}

function line(pid, projectName) {
  let found = lines.get(pid);
  if (found) return found;
  const text = h("span", { class: "upload-strip-text num" });
  const bar = progressBar(0, { label: `Upload to ${projectName}` });
  const link = h("a", { class: "btn small", href: `#/p/${pid}/upload` }, "Show files");
  const close = h("button", { type: "button", class: "btn small ghost", hidden: true, "aria-label": "Dismiss" }, "×");
  // A finished line says so once to screen readers; progress ticks are not read out.
  const done = h("span", { class: "sr-only", role: "status" });
  const row = h("div", { class: "upload-strip-row", dataset: { project: String(pid) } }, text, bar, link, close, done);
  found = { row, text, bar, close, done, timer: 0 };
  lines.set(pid, found);
  strip().append(row);
  document.body.classList.add("has-upload-strip");
  return found;
}

// Toasts sit above the strip, however many lines it has.
function measure() {
  const el = document.getElementById("upload-strip");
  if (el) document.body.style.setProperty("--upload-strip-h", `${el.offsetHeight}px`);
}

/** Show (or update) the project's line: `fraction` of the bytes sent, `text` says what. */
export function showUploadProgress(pid, projectName, text, fraction) {
  const it = line(pid, projectName);
  it.row.classList.remove("finished", "failed");
  it.text.textContent = text;
  it.bar.set(fraction);
  it.close.hidden = true;
  measure();
}

/**
 * The upload ended while its screen was not shown. Without failures the line goes by
 * itself after a while; with failures it stays until dismissed or the upload screen is
 * opened. `onGone` runs when the line goes without the screen being opened.
 */
export function showUploadFinished(pid, projectName, text, { failed = false, onGone = () => {} } = {}) {
  const it = line(pid, projectName);
  it.row.classList.add(failed ? "failed" : "finished");
  it.text.textContent = text;
  it.done.textContent = text;
  it.bar.set(1, failed ? "bad" : "ok");
  it.close.hidden = false;
  const gone = () => {
    hideUpload(pid);
    onGone();
  };
  it.close.onclick = gone;
  window.clearTimeout(it.timer);
  if (!failed) it.timer = window.setTimeout(gone, FINISHED_MS);
  measure();
}

export function hideUpload(pid) {
  const it = lines.get(pid);
  if (!it) return;
  window.clearTimeout(it.timer);
  it.row.remove();
  lines.delete(pid);
  measure();
  if (!lines.size) {
    document.getElementById("upload-strip")?.remove();
    document.body.classList.remove("has-upload-strip");
  }
}
