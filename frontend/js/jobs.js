// Jobs: live progress (stage, message, ETA) from the server's event stream, cancel,
// retry, failures with their message. Falls back to polling when SSE is unavailable.

import { api, BASE } from "./api.js";
import { h, clear, toast, progressBar, stateBadge, fmtDuration, fmtTime } from "./ui.js";
import { actionsPanel } from "./actions.js";
import { jobKinds, jobTitle } from "./jobkinds.js";
import { paramsText, percent, stageText, stepState, stepText } from "./job-text.js";
import { OPEN_JOB } from "./train.js";
import { stepDetail } from "./plan-view.js";
import { nextStepLine } from "./next-step-view.js";

const FINISHED = new Set(["succeeded", "failed", "cancelled"]);

export async function render(root, ctx) {
  const project = ctx.project;
  // Without the registry a job shows its kind's registry name instead of its title.
  const kinds = await jobKinds().catch(() => null);
  const jobs = new Map();
  const views = new Map();
  const listEl = h("div", { id: "job-list", "aria-live": "polite" });
  const live = h("span", { class: "small muted", id: "live-state" }, "connecting…");
  let es = null;
  let poll = 0;
  let tick = 0;

  root.append(
    h("div", { class: "page-head" },
      h("div", { class: "grow" }, h("h1", {}, "Jobs"),
        h("p", {}, "Training and prediction run on the workers; this page follows them live.")),
      live),
    await actionsPanel(project),
    h("section", { class: "card", style: { marginTop: "16px" }, "aria-labelledby": "jobs-title" },
      h("h2", { id: "jobs-title" }, "Recent jobs"), listEl),
  );

  const upsert = (job) => {
    jobs.set(job.id, job);
    let view = views.get(job.id);
    if (!view) {
      view = jobView(job);
      views.set(job.id, view);
    }
    view.update(job);
    order();
  };
  const order = () => orderJobs(listEl, jobs, views);

  const load = async () => {
    const data = await api.get(`/projects/${project.id}/jobs`, { query: { limit: 50 } });
    for (const job of data.items) upsert(job);
    order();
  };
  await load();
  // Train's button on another screen asked for its running chain.
  const asked = Number(sessionStorage.getItem(OPEN_JOB));
  sessionStorage.removeItem(OPEN_JOB);
  if (asked) showJob(asked);

  const connect = () => {
    if (!("EventSource" in window)) {
      startPolling();
      return;
    }
    es = new EventSource(`${BASE}/projects/${project.id}/jobs/events`, { withCredentials: true });
    es.addEventListener("open", () => { live.textContent = "● live"; live.style.color = "var(--ok)"; });
    es.addEventListener("job", (e) => {
      try {
        upsert(JSON.parse(e.data));
      } catch (err) {
        console.warn("bad job event", err);
      }
    });
    es.addEventListener("error", () => {
      live.textContent = "reconnecting…";
      live.style.color = "";
    });
  };
  const startPolling = () => {
    live.textContent = "polling";
    poll = window.setInterval(() => load().catch(() => {}), 2000);
  };
  connect();
  const onLocalJob = (e) => upsert(e.detail);
  window.addEventListener("seagrass:job", onLocalJob);
  // ETAs count down between events.
  tick = window.setInterval(() => { for (const v of views.values()) v.tick(); }, 1000);

  function jobView(job) {
    const bar = progressBar(job.progress, { label: `Progress of job ${job.id}` });
    const pct = h("span", { class: "num small" });
    const title = h("span", { class: "title" });
    const badge = h("span");
    const stage = h("span");
    const eta = h("span", { class: "num" });
    const times = h("span");
    const msg = h("div", { class: "msg" });
    const err = h("div", { class: "err", role: "alert", hidden: true });
    const outcome = h("div", { class: "outcome small" });
    const actions = h("div", { class: "actions" });
    const el = h("article", { class: "job", "data-job-id": String(job.id), "aria-label": `Job ${job.id}`, tabindex: "-1" },
      h("div", {},
        h("div", { class: "row", style: { gap: "10px" } }, title, badge),
        h("div", { class: "meta" }, stage, eta, times),
      ),
      actions,
      h("div", { class: "bar" }, bar, pct),
      h("div", { style: { gridColumn: "1 / -1" } }, msg, err, outcome),
    );
    let current = job;
    const cancelBtn = h("button", { class: "btn small danger", type: "button", onclick: async () => {
      try {
        upsert(await api.post(`/projects/${project.id}/jobs/${current.id}/cancel`, {}));
        toast(`Cancelling job ${current.id}`);
      } catch (e) {
        toast(e.message, "bad");
      }
    } }, "Cancel");
    const retryBtn = h("button", { class: "btn small", type: "button", onclick: async () => {
      try {
        const again = await api.post(`/projects/${project.id}/jobs/${current.id}/retry`, {});
        upsert(again);
        toast(`Retrying as job ${again.id}`, "ok");
      } catch (e) {
        toast(e.message, "bad");
      }
    } }, "Retry");
    const update = (j) => {
      current = j;
      title.textContent = `${jobTitle(kinds, j.kind)} · #${j.id}`;
      clear(badge).append(stateBadge(j.cancel_requested && !FINISHED.has(j.state) ? "cancelling" : j.state));
      const kind = j.state === "failed" ? "bad" : j.state === "succeeded" ? "ok" : j.state === "cancelled" ? "warn" : "";
      bar.set(j.state === "succeeded" ? 1 : j.progress, kind);
      bar.classList.toggle("indeterminate", j.state === "queued");
      pct.textContent = `${percent(j)}%`;
      stage.textContent = stageText(j);
      msg.textContent = j.message || "";
      err.hidden = !j.error;
      err.textContent = j.error || "";
      const started = j.started_at ? `started ${fmtTime(j.started_at)}` : `submitted ${fmtTime(j.created_at)}`;
      const took = j.finished_at && j.started_at ? ` · took ${fmtDuration((new Date(j.finished_at) - new Date(j.started_at)) / 1000)}` : "";
      const params = paramsText(j);
      times.textContent = started + took + (params ? ` · ${params}` : "") + (j.retry_of ? ` · retry of #${j.retry_of}` : "");
      clear(actions);
      if (!FINISHED.has(j.state) && !j.cancel_requested) actions.append(cancelBtn);
      // A job that cannot succeed by running again (e.g. no CLIP weights) offers no Retry.
      if ((j.state === "failed" || j.state === "cancelled") && j.result?.retryable !== false) actions.append(retryBtn);
      renderOutcome(outcome, j, jobs, project);
      tickEta();
    };
    const tickEta = () => {
      if (current.eta_at && current.state === "running") {
        const left = (new Date(current.eta_at) - Date.now()) / 1000;
        eta.textContent = left > 0 ? `ETA ${fmtDuration(left)}` : "finishing…";
      } else eta.textContent = "";
    };
    return { el, update, tick: tickEta };
  }

  /** Bring a job's row into view and focus it (Train's button opens its chain so). */
  function showJob(id) {
    const el = views.get(id)?.el;
    if (!el) return;
    el.scrollIntoView({ block: "center" });
    el.focus({ preventScroll: true });
  }
  const onShowJob = (e) => showJob(e.detail);
  window.addEventListener("seagrass:show-job", onShowJob);

  return () => {
    window.removeEventListener("seagrass:show-job", onShowJob);
    window.removeEventListener("seagrass:job", onLocalJob);
    es?.close();
    window.clearInterval(poll);
    window.clearInterval(tick);
  };
}

/** What became of a job: the Train chain's steps (each with its own job's state, from
 * ``jobs``), a training's promotion decision. */
function renderOutcome(box, j, jobs, project) {
  clear(box);
  const plan = j.result?.plan;
  if (plan) {
    box.append(h("ol", { class: "train-steps", "aria-label": `Steps of Train job ${j.id}` }, plan.steps.map((s) => {
      const child = s.job_id ? jobs.get(s.job_id) : undefined;
      const state = stepState(s, j, child).replace(/ /g, "-");
      return h("li", { "data-step": s.step, class: s.run ? `step-${state}` : "step-skipped" },
        h("strong", {}, s.title), " · ", stepText(s, j, child),
        s.run ? null : stepDetail(s));
    })));
  }
  // A finished Train says what comes next.
  if (j.result?.summary) box.append(h("p", { class: "ok-text" }, j.result.summary), plan ? nextStepLine(project, { id: `next-after-${j.id}` }) : "");
  // The Train panel above says what serves; a finished chain (its result names what
  // serves) changed it.
  const servingLine = document.querySelector("#serving-label");
  if (j.result?.serving && servingLine) servingLine.textContent = `Serving now: ${j.result.serving.label}`;
  if (j.result?.held_out_decision) {
    const promoted = j.result.held_out_decision === "promoted";
    box.append(h("p", { "data-decision": j.result.held_out_decision },
      promoted ? `Promoted: ${j.result.decision_reason}.` : `Kept as a candidate: ${j.result.decision_reason}.`,
      j.result.what_next ? h("div", { class: "muted" }, `What would change that: ${j.result.what_next}.`) : null));
  }
}

/** Show the jobs' views newest first (moving only those out of place), or say there are none. */
function orderJobs(listEl, jobs, views) {
  const sorted = [...jobs.values()].sort((a, b) => b.id - a.id);
  if (!sorted.length) {
    clear(listEl).append(h("div", { class: "empty" }, "No jobs yet. Train (above) starts them: each training step, then a prediction for every photo."));
    return;
  }
  const empty = listEl.querySelector(".empty");
  if (empty) empty.remove();
  sorted.forEach((job, i) => {
    const el = views.get(job.id).el;
    if (listEl.children[i] !== el) listEl.insertBefore(el, listEl.children[i] || null);
  });
}
