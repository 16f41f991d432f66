// Small DOM toolkit: an element builder, toasts, dialogs and formatters.

/** Build an element. attrs: class, dataset, on* handlers, aria-*, style (object or string). */
export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs || {})) {
    if (value === undefined || value === null || value === false) continue;
    if (key === "class") el.className = value;
    else if (key === "dataset") Object.assign(el.dataset, value);
    else if (key === "style" && typeof value === "object") Object.assign(el.style, value);
    else if (key.startsWith("on") && typeof value === "function") el.addEventListener(key.slice(2), value);
    else if (key === "html") el.innerHTML = value;
    else if (key in el && typeof value !== "string" && key !== "list") el[key] = value;
    else el.setAttribute(key, value === true ? "" : String(value));
  }
  append(el, children);
  return el;
}

function append(el, children) {
  for (const child of children) {
    if (child === null || child === undefined || child === false) continue;
    if (Array.isArray(child)) append(el, child);
    else el.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
}

export function svg(tag, attrs = {}, ...children) {
  const el = document.createElementNS("http://www.w3.org/2000/svg", tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (value === undefined || value === null) continue;
    if (key.startsWith("on") && typeof value === "function") el.addEventListener(key.slice(2), value);
    else el.setAttribute(key, String(value));
  }
  for (const child of children.flat()) {
    if (child === null || child === undefined || child === false) continue;
    el.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return el;
}

export function clear(el) {
  while (el.firstChild) el.removeChild(el.firstChild);
  return el;
}

// Toasts belong to the screen that showed them and go when the screen changes; a
// sticky one (an error that matters) stays across screens until it is dismissed. They
// stack in one place (the window's foot, right of the photo column at desktop width),
// at most MAX_TOASTS at once, and the screens keep that place's height free of controls
// (the --toasts-h the stack reports, read by the CSS).
let screenGeneration = 0;
const TOAST_MS = { bad: 7000, warn: 6000 };
const MAX_TOASTS = 3;
let toastObserver = null;

function watchToastHeight(box) {
  if (toastObserver || !("ResizeObserver" in window)) return;
  toastObserver = new ResizeObserver(() => {
    const height = box.children.length ? box.getBoundingClientRect().height : 0;
    document.documentElement.style.setProperty("--toasts-h", `${Math.ceil(height)}px`);
    document.body.classList.toggle("has-toasts", height > 0);
  });
  toastObserver.observe(box);
}

/**
 * Show a message. opts.sticky: stays, across screens, until dismissed (errors that
 * matter). opts.carry: also outlives the next screen change (said just before
 * navigating, or news that applies wherever the reviewer goes next). opts.ms: how long a
 * passing message stays. opts.action: {label, ariaLabel, onclick}, a button that runs
 * onclick and dismisses the message.
 */
export function toast(message, kind = "", { sticky = false, carry = false, ms = 0, action = null } = {}) {
  const box = document.getElementById("toasts");
  if (!box) return null;
  watchToastHeight(box);
  const text = h("span", { class: "toast-text" }, message);
  const act = action ? h("button", { type: "button", class: "toast-action", "aria-label": action.ariaLabel || action.label, onclick: () => { item.remove(); action.onclick(); } }, action.label) : null;
  const close = h("button", { type: "button", class: "toast-close", "aria-label": "Dismiss this message", onclick: () => item.remove() }, "×");
  const item = h("div", { class: `toast ${kind}${sticky ? " sticky" : ""}`, dataset: { screen: String(screenGeneration + (carry ? 1 : 0)) } }, text, act, close);
  // The same message again replaces the one showing: a repeated key adds no pile.
  for (const el of [...box.children]) if (el.className === item.className && el.firstChild.textContent === text.textContent) el.remove();
  box.append(item);
  // The oldest passing messages make room first, then the oldest sticky ones.
  while (box.children.length > MAX_TOASTS) {
    const passing = [...box.children].find((el) => !el.classList.contains("sticky"));
    (passing || box.firstElementChild).remove();
  }
  if (!sticky) window.setTimeout(() => item.remove(), ms || (TOAST_MS[kind] ?? 3500));
  return item;
}

/** The router calls this on every screen change: the last screen's toasts go. */
export function clearScreenToasts() {
  screenGeneration += 1;
  const box = document.getElementById("toasts");
  if (!box) return;
  for (const el of [...box.children]) {
    if (!el.classList.contains("sticky") && Number(el.dataset.screen) < screenGeneration) el.remove();
  }
}

/** A modal dialog; resolves with the value of the button pressed (or null on Escape). */
export function dialog({ title, body, buttons = [{ label: "OK", value: true, primary: true }], wide = false }) {
  return new Promise((resolve) => {
    const dlg = h("dialog", { "aria-labelledby": "dlg-title", style: wide ? { maxWidth: "min(900px, 96vw)" } : {} });
    const foot = h("div", { class: "dlg-foot" });
    for (const btn of buttons) {
      foot.append(
        h("button", {
          type: "button",
          class: `btn ${btn.primary ? "primary" : ""} ${btn.danger ? "danger" : ""}`,
          "data-value": String(btn.value),
          onclick: () => { dlg.close(); resolve(typeof btn.value === "function" ? btn.value() : btn.value); },
        }, btn.label),
      );
    }
    dlg.append(
      h("div", { class: "dlg-head" }, h("h2", { id: "dlg-title" }, title)),
      h("div", { class: "dlg-body" }, body),
      foot,
    );
    dlg.addEventListener("cancel", () => resolve(null));
    dlg.addEventListener("close", () => window.setTimeout(() => dlg.remove(), 0));
    document.body.append(dlg);
    dlg.showModal();
    const primary = foot.querySelector(".btn.primary") || foot.querySelector(".btn");
    primary?.focus();
  });
}

/** A read-only text field named ``label`` with a copy button beside it. */
export function copyRow(label, value) {
  const field = h("input", { type: "text", readonly: true, value, class: "mono", style: { width: "100%" }, "aria-label": label });
  const copy = h("button", { type: "button", class: "btn small", "aria-label": `Copy ${label}`, onclick: async () => {
    field.select();
    try {
      await navigator.clipboard.writeText(value);
      toast("Copied", "ok");
    } catch {
      document.execCommand?.("copy");
    }
  } }, "Copy");
  return h("div", { class: "row" }, field, copy);
}

/** Show a one-time link or token with a copy button; it is not shown again. ``more`` is
 * shown below the note (what to do with the value next). */
export function showOnce(title, value, note, more = null) {
  return dialog({
    title,
    body: h("div", {}, copyRow(title, value), h("p", { class: "muted small" }, note), more),
  });
}

/** A link's warning from the server (it opens only on the server itself), or nothing. */
export function linkWarning(link) {
  return link?.warning ? h("p", { class: "notice small", "data-link-warning": "" }, `${link.warning}. Until whoever runs the server does so, this link works only for someone sitting at it.`) : null;
}

/** Confirm a job start: shows what will run on which data before anything is submitted. */
export function confirmRun(title, rows, note, confirmLabel = "Start") {
  const dl = h("dl", { class: "summary" });
  for (const [k, v] of rows) dl.append(h("dt", {}, k), h("dd", {}, v));
  return dialog({
    title,
    body: h("div", {}, dl, note ? h("p", { class: "muted small" }, note) : null),
    buttons: [
      { label: "Cancel", value: false },
      { label: confirmLabel, value: true, primary: true },
    ],
  });
}

export function fmtPct(x, digits = 0) {
  if (x === null || x === undefined || Number.isNaN(x)) return "–";
  return `${(x * 100).toFixed(digits)}%`;
}

export function fmtNum(x, digits = 3) {
  if (x === null || x === undefined || Number.isNaN(Number(x))) return "–";
  return Number(x).toFixed(digits);
}

export function fmtBytes(n) {
  if (!Number.isFinite(n)) return "";
  if (n < 1024) return `${n} B`;
  if (n < 1024 ** 2) return `${(n / 1024).toFixed(1)} KB`;
  if (n < 1024 ** 3) return `${(n / 1024 ** 2).toFixed(1)} MB`;
  return `${(n / 1024 ** 3).toFixed(2)} GB`;
}

export function fmtDuration(seconds) {
  if (seconds === null || seconds === undefined || !Number.isFinite(seconds)) return "";
  const s = Math.max(0, Math.round(seconds));
  if (s < 60) return `${s}s`;
  if (s < 3600) return `${Math.floor(s / 60)}m ${String(s % 60).padStart(2, "0")}s`;
  return `${Math.floor(s / 3600)}h ${String(Math.floor((s % 3600) / 60)).padStart(2, "0")}m`;
}

export function fmtTime(iso) {
  if (!iso) return "";
  const d = new Date(iso);
  if (Number.isNaN(d.getTime())) return String(iso);
  return d.toLocaleString(undefined, { dateStyle: "medium", timeStyle: "short" });
}

export function progressBar(value, { big = false, kind = "", label = "Progress" } = {}) {
  const pct = Math.max(0, Math.min(1, Number(value) || 0)) * 100;
  const span = h("span", { style: { width: `${pct}%` } });
  const bar = h("div", {
    class: `progress ${big ? "big" : ""} ${kind}`,
    role: "progressbar",
    "aria-label": label,
    "aria-valuemin": "0",
    "aria-valuemax": "100",
    "aria-valuenow": String(Math.round(pct)),
  }, span);
  bar.set = (v, k) => {
    const p = Math.max(0, Math.min(1, Number(v) || 0)) * 100;
    span.style.width = `${p}%`;
    bar.setAttribute("aria-valuenow", String(Math.round(p)));
    if (k !== undefined) bar.className = `progress ${big ? "big" : ""} ${k}`;
  };
  return bar;
}

export function stateBadge(state) {
  const map = {
    queued: "neutral", pending: "neutral", running: "info", started: "info", succeeded: "ok",
    success: "ok", failed: "bad", failure: "bad", cancelled: "warn", canceled: "warn",
    active: "ok", candidate: "info", retired: "neutral", reviewed: "ok", partial: "warn",
    partly: "warn", unreviewed: "neutral", none: "neutral", stored: "ok", duplicate: "warn",
    rejected: "bad", error: "bad", uploading: "info", waiting: "neutral", cancelling: "warn", skipped: "neutral", failed_upload: "bad",
  };
  return h("span", { class: `badge ${map[String(state).toLowerCase()] || "neutral"}` }, String(state));
}

export const LOGO = () => {
  const wrap = document.createElement("span");
  wrap.innerHTML =
    '<svg viewBox="0 0 32 32" aria-hidden="true"><rect width="32" height="32" rx="7" fill="#0f6b74"/>' +
    '<path d="M10 27c0-8 2-14 5-19M16 27c0-6 0-12 3-17M22 27c0-5-1-9 1-13" stroke="#a6e3c8" ' +
    'stroke-width="2.4" fill="none" stroke-linecap="round"/></svg>';
  return wrap.firstChild;
};

/** Debounce a function (used by filter inputs). */
export function debounce(fn, ms = 250) {
  let t = 0;
  return (...args) => {
    window.clearTimeout(t);
    t = window.setTimeout(() => fn(...args), ms);
  };
}

export function isTyping(event) {
  const t = event.target;
  if (!(t instanceof HTMLElement)) return false;
  const tag = t.tagName;
  if (tag === "INPUT" && ["range", "checkbox", "radio", "button", "color"].includes(t.type)) return false;
  return tag === "INPUT" || tag === "TEXTAREA" || tag === "SELECT" || t.isContentEditable;
}
