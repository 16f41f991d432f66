// The line a save and every screen show about the next retraining.
import { test } from "node:test";
import assert from "node:assert/strict";
import { aboutTime, retrainLine, showOutcome } from "../../../frontend/js/retrain-words.js";

const NOW = Date.parse("2026-12-24T10:00:00Z");

test("waiting says how many more reviewed images start one", () => {
  assert.equal(retrainLine({ state: "waiting", text: "3 more reviewed images start a retraining." }), "3 more reviewed images start a retraining.");
});

test("a running retraining says its time left from the job's ETA", () => {
  const status = {
    state: "running", text: "Retraining SeaFeats with your 12 corrections", waiting_corrections: 0,
    running: { state: "running", progress: 0.4, eta_at: "2026-12-24T10:00:41Z" },
  };
  assert.equal(retrainLine(status, NOW), "Retraining SeaFeats with your 12 corrections: about 40 s left.");
  status.running.eta_at = null;
  assert.equal(retrainLine(status, NOW), "Retraining SeaFeats with your 12 corrections: 40% done.");
  status.running.state = "queued";
  status.waiting_corrections = 1;
  assert.equal(retrainLine(status, NOW), "Retraining SeaFeats with your 12 corrections: waiting for a worker. 1 correction saved since count for the next one.");
});

test("times read as people say them", () => {
  assert.equal(aboutTime(2), "about 5 s");
  assert.equal(aboutTime(150), "about 3 min");
});

test("an outcome shows until dismissed, for a day", () => {
  const outcome = { job_id: 7, finished_at: "2026-12-24T09:00:00Z" };
  assert.equal(showOutcome(outcome, [], NOW), true);
  assert.equal(showOutcome(outcome, [7], NOW), false);
  assert.equal(showOutcome({ job_id: 8, finished_at: "2026-12-22T09:00:00Z" }, [], NOW), false);
  assert.equal(showOutcome(null, [], NOW), false);
});
