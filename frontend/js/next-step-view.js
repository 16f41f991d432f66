// The next step as a sentence and a link, filled from the server's counts once they
// arrive (next-step.js decides it).

import { h } from "./ui.js";
import { projectProgress } from "./data.js";
import { nextStep } from "./next-step.js";

/** The next step for `project`, or null when its counts could not be read. */
export async function readNextStep(project) {
  const progress = await projectProgress(project.id).catch(() => null);
  return progress ? { progress, next: nextStep(progress, { pid: project.id, keys: tagKeys(project) }) } : null;
}

export function tagKeys(project) {
  return Math.min(9, project.classList.length);
}

/** A "what comes next" line with its link (hidden until the counts arrive). */
export function nextStepLine(project, { id }) {
  const text = h("span", {});
  const link = h("a", { class: "btn small primary", href: "#" });
  const line = h("p", { class: "next-step small", id, hidden: true }, h("strong", {}, "Next: "), text, " ", link);
  readNextStep(project).then((read) => {
    if (!read) return;
    text.textContent = read.next.text;
    link.textContent = `${read.next.action} →`;
    link.href = read.next.href;
    line.dataset.step = read.next.key;
    line.hidden = false;
  });
  return line;
}
