// What a job row says, in words: its stage while it runs, its inputs, and each step of a
// Train chain. The figures (a chain's progress is its steps' progress) come from the
// server; this only words them, so the row never contradicts itself.

import { plural } from "./words.js";

const FINISHED = new Set(["succeeded", "failed", "cancelled"]);

/** Where a job is now: its stage only while it runs (a finished job's last stage is old news). */
export function stageText(job) {
  if (job.state === "queued") return "Waiting for a worker";
  if (job.state === "running" && job.stage) return `Stage: ${job.stage}`;
  return "";
}

/** Percent of a job done, as the row shows it. */
export function percent(job) {
  return Math.round((job.state === "succeeded" ? 1 : job.progress || 0) * 100);
}

/** The job's inputs worth showing: scalars, and how many images a list names. */
export function paramsText(job) {
  const params = Object.entries(job.inputs || {})
    .filter(([k, v]) => v !== null && typeof v !== "object" && k !== "skip_existing")
    .map(([k, v]) => `${k.replace(/_/g, " ")} ${v}`);
  // Long lists come summarised; input_sizes has their full length.
  if (Array.isArray(job.inputs?.image_ids)) {
    params.unshift(plural(job.input_sizes?.image_ids ?? job.inputs.image_ids.length, "image"));
  }
  return params.join(", ");
}

/** A chain step's state: its plan's, else its own job's (the list has it), else waiting
 * for the steps before it; "not reached" once the chain finished without it. */
export function stepState(step, chain, child) {
  const state = step.state || (step.job_id && child?.state) || null;
  if (state) return state;
  return FINISHED.has(chain.state) ? "not reached" : "waiting";
}

/** One step of a chain, in words: what it is doing and its own job. */
export function stepText(step, chain, child) {
  if (!step.run) return step.why;
  const state = stepState(step, chain, child);
  const how = state === "running" && child?.state === "running" ? `running, ${percent(child)}%` : state;
  return `${how}${step.job_id ? ` (job #${step.job_id})` : ""}`;
}
