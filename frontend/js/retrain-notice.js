// Where a project's retraining stands, on every screen. One watcher per project screen
// reads GET /projects/{id}/retraining-status (every few seconds while a training runs,
// less often otherwise, and at once when a save answers with it), tells the screen's
// listeners ("seagrass:retrain"), and shows the last retraining's outcome in a banner
// under the header until the person dismisses it. The review screen's line says what
// the next save leads to, with Retrain now when retraining is by hand.

import { api } from "./api.js";
import { h, clear, toast } from "./ui.js";
import { retrainLine, showOutcome } from "./retrain-words.js";

const FAST_MS = 3000;
const SLOW_MS = 20000;
const EVENT = "seagrass:retrain";
const seenKey = (pid) => `seagrass.retrain-seen.${pid}`;

function dismissed(pid) {
  try {
    return JSON.parse(localStorage.getItem(seenKey(pid)) || "[]");
  } catch {
    return [];
  }
}

function dismiss(pid, jobId) {
  localStorage.setItem(seenKey(pid), JSON.stringify([...dismissed(pid), jobId].slice(-50)));
}

// The latest status read, for a screen that starts listening after it arrived.
let latest = null;

/** Hand a status read elsewhere (a save's answer) to the screen's listeners. */
export function announceRetrain(status, project) {
  if (!status) return;
  latest = { pid: project.id, status };
  window.dispatchEvent(new CustomEvent(EVENT, { detail: status }));
}

/** The outcome banner for `project`, kept up to date; returns [element, stop]. */
export function retrainNotice(project) {
  const box = h("div", { class: "retrain-notice", id: "retrain-notice", hidden: true });
  let timer = 0;
  let stopped = false;
  const show = (status) => {
    const outcome = status?.outcome;
    if (!showOutcome(outcome, dismissed(project.id))) {
      box.hidden = true;
      return;
    }
    const bad = outcome.decision === "failed" || outcome.decision === "cancelled";
    const head = { promoted: "Retraining done", kept: "Retraining done", failed: "Retraining failed", cancelled: "Retraining cancelled" }[outcome.decision] || "Retraining finished";
    box.className = `retrain-notice ${bad ? "bad" : outcome.decision === "promoted" ? "ok" : "info"}`;
    box.setAttribute("role", bad ? "alert" : "status");
    box.dataset.job = String(outcome.job_id);
    box.dataset.decision = outcome.decision;
    // On a phone the notice keeps to three lines above the work until asked for all.
    const more = h("button", { class: "btn small ghost notice-more", type: "button", "aria-expanded": "false", "aria-controls": "retrain-notice-text", onclick: () => {
      const open = box.classList.toggle("open");
      more.setAttribute("aria-expanded", String(open));
      more.textContent = open ? "Less" : "More";
    } }, "More");
    clear(box).append(
      h("p", { id: "retrain-notice-text" }, h("strong", {}, `${head}: `), outcome.text, " ",
        h("a", { href: `#/p/${project.id}/models` }, "Models"), " · ",
        h("a", { href: `#/p/${project.id}/jobs` }, "Jobs")),
      more,
      h("button", { class: "btn small ghost", type: "button", id: "retrain-dismiss", "aria-label": "Dismiss this retraining notice", onclick: () => {
        dismiss(project.id, outcome.job_id);
        box.hidden = true;
      } }, "Dismiss"));
    box.hidden = false;
  };
  const schedule = (status) => {
    window.clearTimeout(timer);
    if (!stopped) timer = window.setTimeout(read, status?.state === "running" ? FAST_MS : SLOW_MS);
  };
  const adopt = (status) => {
    show(status);
    schedule(status);
  };
  const read = async () => {
    if (stopped) return;
    try {
      announceRetrain(await api.get(`/projects/${project.id}/retraining-status`), project);
    } catch {
      schedule(null); // the next read may work; the screen itself says when the server is gone
    }
  };
  const onStatus = (e) => adopt(e.detail);
  window.addEventListener(EVENT, onStatus);
  read();
  const stop = () => {
    stopped = true;
    window.clearTimeout(timer);
    window.removeEventListener(EVENT, onStatus);
  };
  return [box, stop];
}

/** The review screen's line: what the next save leads to; Retrain now when by hand. */
export function retrainLineEl(project) {
  const text = h("span", { id: "retrain-next-text" });
  const now = h("button", { class: "btn small", type: "button", id: "retrain-now", hidden: true }, "Retrain now");
  const line = h("p", { class: "retrain-next small", id: "retrain-next", "aria-live": "polite", hidden: true }, text, " ", now);
  let status = latest?.pid === project.id ? latest.status : null;
  const draw = () => {
    line.hidden = !status;
    text.textContent = retrainLine(status);
    line.dataset.state = status?.state || "";
    now.hidden = status?.state !== "manual";
  };
  now.addEventListener("click", async () => {
    now.disabled = true;
    try {
      const started = await api.post(`/projects/${project.id}/retrain`, {});
      toast(`Retraining started: ${retrainLine(started)}`, "ok");
      announceRetrain(started, project);
    } catch (err) {
      toast(`Not started: ${err.message}`, "bad");
    } finally {
      now.disabled = false;
    }
  });
  const onStatus = (e) => {
    status = e.detail;
    draw();
  };
  window.addEventListener(EVENT, onStatus);
  // The time left counts down between reads.
  const tick = window.setInterval(() => { if (status?.state === "running") draw(); }, 1000);
  const stop = () => {
    window.removeEventListener(EVENT, onStatus);
    window.clearInterval(tick);
  };
  draw();
  return { line, stop };
}
