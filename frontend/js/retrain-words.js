// What a project's retraining status (GET /projects/{id}/retraining-status) says in a
// line: the server's sentence, and for a running retraining its time left (from the
// job's ETA) or its progress, and the corrections saved since, which count for the next
// one. No DOM here (node tests).

import { plural } from "./words.js";

/** Seconds as "about 40 s" / "about 3 min". */
export function aboutTime(seconds) {
  if (seconds < 60) return `about ${Math.max(5, Math.round(seconds / 5) * 5)} s`;
  return `about ${Math.round(seconds / 60)} min`;
}

/** The line for `status` at time `now` (ms). */
export function retrainLine(status, now = Date.now()) {
  if (!status) return "";
  const run = status.running;
  if (status.state !== "running") return status.text;
  let how = "";
  if (run?.state === "queued") how = ": waiting for a worker";
  else if (run?.eta_at) {
    const left = (new Date(run.eta_at).getTime() - now) / 1000;
    how = left > 0 ? `: ${aboutTime(left)} left` : ": finishing";
  } else if (run) how = `: ${Math.round((run.progress || 0) * 100)}% done`;
  const more = status.waiting_corrections
    ? `. ${plural(status.waiting_corrections, "correction")} saved since count for the next one.`
    : ".";
  return `${status.text}${how}${more}`;
}

/** Whether the outcome should be shown: finished in the last day and not dismissed. */
export function showOutcome(outcome, dismissed, now = Date.now()) {
  if (!outcome || dismissed.includes(outcome.job_id)) return false;
  const at = outcome.finished_at ? new Date(outcome.finished_at).getTime() : now;
  return now - at < 24 * 3600 * 1000;
}
