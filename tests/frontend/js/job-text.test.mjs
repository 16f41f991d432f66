import { test } from "node:test";
import assert from "node:assert/strict";
import { paramsText, stageText, stepText } from "../../../frontend/js/job-text.js";
import { plural } from "../../../frontend/js/words.js";

test("plural fits the noun to the count", () => {
  assert.equal(plural(0, "image"), "0 images");
  assert.equal(plural(1, "image"), "1 image");
  assert.equal(plural(2, "image"), "2 images");
  assert.equal(plural(1, "patch", "patches"), "1 patch");
});

test("a finished job shows no stage; a running one its stage; a queued one waits", () => {
  assert.equal(stageText({ state: "succeeded", stage: "starting" }), "");
  assert.equal(stageText({ state: "failed", stage: "starting" }), "");
  assert.equal(stageText({ state: "running", stage: "training" }), "Stage: training");
  assert.equal(stageText({ state: "queued", stage: "" }), "Waiting for a worker");
});

test("a job's image list is counted in words", () => {
  assert.equal(paramsText({ inputs: { image_ids: [7] } }), "1 image");
  assert.equal(paramsText({ inputs: { image_ids: [1, 2] }, input_sizes: { image_ids: 40 } }), "40 images");
});

test("a step says what its own job is doing, never waiting while that job runs", () => {
  const chain = { state: "running" };
  const step = { run: true, state: null, job_id: 2 };
  assert.equal(stepText(step, chain, { state: "running", progress: 0.45 }), "running, 45% (job #2)");
  assert.equal(stepText({ ...step, state: "running" }, chain, undefined), "running (job #2)");
  assert.equal(stepText({ run: true, state: null }, chain, undefined), "waiting");
  assert.equal(stepText({ run: true, state: null }, { state: "failed" }, undefined), "not reached");
  assert.equal(stepText({ run: true, state: "succeeded", job_id: 3 }, chain, undefined), "succeeded (job #3)");
  assert.equal(stepText({ run: false, why: "skipped: no CLIP" }, chain, undefined), "skipped: no CLIP");
});
