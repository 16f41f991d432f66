// The primary Train button: the whole recipe as one chain, its plan shown before it
// starts. It says why it cannot start yet (and what to do first), shows a chain that
// runs (with its progress, which is its steps' progress) and opens that chain instead
// of starting another, and opens one check-before-starting dialog however often it is
// pressed.

import { api, ApiError } from "./api.js";
import { h, clear, toast, dialog } from "./ui.js";
import { navigate } from "./state.js";
import { percent } from "./job-text.js";
import { stepDetail } from "./plan-view.js";

/** Where Train's button leaves the id of the chain the Jobs screen is to open. */
export const OPEN_JOB = "seagrass.open-job";
const RUNNING = new Set(["queued", "running"]);
// How often a running chain's progress is read again for the button.
const POLL_MS = 2000;

const onJobs = () => location.hash.endsWith("/jobs");

/** Show a job on the Jobs screen: its row, in view and focused. */
export function openJob(project, jobId) {
  if (onJobs()) {
    window.dispatchEvent(new CustomEvent("seagrass:show-job", { detail: jobId }));
    return;
  }
  sessionStorage.setItem(OPEN_JOB, String(jobId));
  navigate(`/p/${project.id}/jobs`);
}

/** The Train button and the line under it that says why it cannot start, for ``read``
 * (GET /train, or null when it could not be read). */
export function trainControl(project, read) {
  const button = h("button", { class: "btn primary", type: "button", id: "train", "aria-label": "Train" }, "Train");
  const why = h("p", { class: "notice", id: "train-blocked", hidden: true });
  let chain = null;
  let busy = false;
  let timer = 0;

  const show = (now) => {
    chain = now?.job && RUNNING.has(now.job.state) ? now.job : null;
    const blocked = chain ? null : now?.blocked;
    if (chain) {
      const done = chain.state === "queued" ? "waiting for a worker" : `${percent(chain)}%`;
      button.textContent = `Train running · ${done}`;
      button.setAttribute("aria-label", `Train is running (job #${chain.id}), ${done}: show it`);
    } else {
      button.textContent = "Train";
      button.setAttribute("aria-label", "Train");
    }
    button.disabled = Boolean(blocked);
    why.hidden = !blocked;
    clear(why);
    if (blocked) {
      button.setAttribute("aria-describedby", "train-blocked");
      const noPhotos = /no photos/.test(blocked.reason);
      why.append(`${blocked.reason} ${blocked.next_step} `,
        h("a", { href: `#/p/${project.id}/${noPhotos ? "upload" : "gallery"}` }, noPhotos ? "Go to Upload" : "Go to the gallery"));
    } else button.removeAttribute("aria-describedby");
    window.clearTimeout(timer);
    if (chain) timer = window.setTimeout(refresh, POLL_MS);
  };
  const refresh = async () => {
    if (!button.isConnected) return; // the screen changed
    try {
      show(await api.get(`/projects/${project.id}/train`));
    } catch {
      timer = window.setTimeout(refresh, POLL_MS * 2);
    }
  };

  button.addEventListener("click", async () => {
    if (chain) {
      openJob(project, chain.id);
      return;
    }
    if (busy) return; // a second press while its dialog opens or its job starts
    busy = true;
    try {
      const started = await startTrain(project, show);
      if (started) show({ job: started });
    } finally {
      busy = false;
    }
  });
  show(read);
  return [button, why];
}

/** Read the plan again, show it in a dialog, and start the chain once confirmed; the
 * started job, or null. A chain that already runs is shown instead of the dialog. */
async function startTrain(project, show) {
  let now;
  try {
    now = await api.get(`/projects/${project.id}/train`);
  } catch (err) {
    toast(err.message, "bad");
    return null;
  }
  show(now);
  if (now.job && RUNNING.has(now.job.state)) {
    toast(`Train is already running (job #${now.job.id}): here is its progress.`, "", { carry: !onJobs() });
    openJob(project, now.job.id);
    return null;
  }
  if (now.blocked) return null;
  const steps = h("ol", { class: "train-steps" }, now.plan.steps.map((s) =>
    h("li", { "data-step": s.step, class: s.run ? "" : "step-skipped" }, h("strong", {}, s.title), " · ",
      s.why, stepDetail(s))));
  const ok = await dialog({
    title: "Train: check before starting",
    body: h("div", {}, h("p", {}, now.plan.summary), steps),
    buttons: [{ label: "Cancel", value: false }, { label: "Start Train", value: true, primary: true }],
  });
  if (!ok) return null;
  try {
    const started = await api.post(`/projects/${project.id}/train`, {});
    toast(`Train started (job #${started.job.id}): its steps and progress are below.`, "ok", { carry: !onJobs() });
    window.dispatchEvent(new CustomEvent("seagrass:job", { detail: started.job }));
    if (!onJobs()) navigate(`/p/${project.id}/jobs`);
    return started.job;
  } catch (err) {
    const existing = err instanceof ApiError ? err.problem?.existing_job : null;
    if (existing) {
      openJob(project, existing.id);
      toast(`Train is already running (job #${existing.id}): here is its progress.`, "", { carry: !onJobs() });
      return existing;
    }
    toast(err.message, "bad");
    return null;
  }
}
