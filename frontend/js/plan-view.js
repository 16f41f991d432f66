// How Train's plan reads on a screen: each step says what it gives (or why it is
// skipped) in plain words, with the technical detail folded away, and what this server
// lacks is said once, with who can fix it and, folded, how.

import { h } from "./ui.js";

/** A step's technical detail behind a disclosure; null when it has none. */
export function stepDetail(step) {
  if (!step.detail) return null;
  return h("details", { class: "step-detail small" }, h("summary", {}, "Details"), h("p", { class: "muted" }, step.detail));
}

/** The plan's one notice (e.g. no CLIP weights) with how to fix it folded; null when none. */
export function planNotice(plan) {
  if (!plan.notice) return null;
  return h("div", { class: "notice", id: "plan-notice", role: "note" },
    h("p", {}, plan.notice),
    plan.notice_how ? h("details", { class: "small" },
      h("summary", {}, "How the person who runs the server adds it"),
      h("p", { id: "plan-notice-how" }, withCode(plan.notice_how))) : null);
}

// `command` spans as <code>, so a command reads as one.
function withCode(text) {
  return text.split("`").map((part, i) => (i % 2 ? h("code", {}, part) : part));
}
