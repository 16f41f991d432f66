// The project's next step from its counts: every prompt reads this one rule.
import { test } from "node:test";
import assert from "node:assert/strict";
import { nextStep, workflowSteps, STEP_KEYS } from "../../../frontend/js/next-step.js";

const at = (extra = {}) => ({ images: 0, tagged: 0, models: 0, predicted: 0, reviewed_cells: 0, reviewed_images: 0, training: false, ...extra });
const next = (extra) => nextStep(at(extra), { pid: 4, keys: 3 });

test("an empty project uploads first", () => {
  const step = next({});
  assert.equal(step.key, "upload");
  assert.equal(step.href, "#/p/4/upload");
});

test("a folder upload that tagged every photo leads to Train, not to tagging", () => {
  const step = next({ images: 6, tagged: 6 });
  assert.equal(step.key, "train");
  assert.equal(step.href, "#/p/4/models");
  assert.match(step.text, /All 6 photos are tagged: press Train/);
  assert.doesNotMatch(`${step.text} ${step.action}`, /[Tt]ag them/);
});

test("untagged photos before any model: tag them, saying how many and that Train can go ahead", () => {
  const none = next({ images: 5 });
  assert.equal(none.key, "tag");
  assert.equal(none.href, "#/p/4/gallery");
  assert.match(none.text, /keys 1–3/);
  const some = next({ images: 5, tagged: 4 });
  assert.equal(some.key, "tag");
  assert.match(some.text, /^1 photo of 5 has no tag yet: .*the 4 tagged/);
  assert.equal(some.action, "Tag the 1 untagged photo");
});

test("before any model nothing points to reviewing patches", () => {
  for (const counts of [{ images: 3 }, { images: 3, tagged: 3 }, { images: 3, tagged: 1 }, { images: 3, tagged: 3, training: true }]) {
    const step = next(counts);
    assert.notEqual(step.key, "review");
    assert.doesNotMatch(step.href, /review/);
  }
});

test("a training under way is followed on the Jobs screen", () => {
  const step = next({ images: 3, tagged: 3, training: true });
  assert.equal(step.key, "train");
  assert.equal(step.href, "#/p/4/jobs");
});

test("after Train: review the patch maps once every photo has one, then the cover report", () => {
  const review = next({ images: 3, tagged: 3, models: 1, predicted: 3 });
  assert.equal(review.key, "review");
  assert.equal(review.href, "#/p/4/review");
  const cover = next({ images: 3, tagged: 3, models: 1, predicted: 3, reviewed_cells: 12, reviewed_images: 1 });
  assert.equal(cover.key, "cover");
  assert.match(cover.text, /12 cells reviewed/);
});

test("photos uploaded untagged after a model exists wait for their patch maps, not for tags", () => {
  const step = next({ images: 8, tagged: 6, models: 2, predicted: 6, reviewed_cells: 4 });
  assert.equal(step.key, "predict");
  assert.match(step.text, /^2 photos are waiting for a patch map/);
  const bar = workflowSteps(at({ images: 8, tagged: 6, models: 2, predicted: 6, reviewed_cells: 4 }), { pid: 4, keys: 3 });
  assert.equal(bar.list[1][1], true, "tagging stays done");
  assert.equal(STEP_KEYS[bar.current], "predict");
});

test("the step bar: done ones ticked, the next step current", () => {
  const empty = workflowSteps(at(), { pid: 4, keys: 3 });
  assert.equal(empty.current, 0);
  assert.equal(empty.list[0][2], "#/p/4/upload");
  assert.equal(empty.list[1][0], "Tag photos (keys 1–3)");
  const tagged = workflowSteps(at({ images: 2, tagged: 2 }), { pid: 4, keys: 3 });
  assert.deepEqual(tagged.list.map(([, done]) => done), [true, true, false, false, false, false]);
  assert.equal(tagged.current, 2);
  const partly = workflowSteps(at({ images: 3, tagged: 2 }), { pid: 4, keys: 3 });
  assert.equal(partly.list[1][1], false, "an untagged photo before any model leaves tagging undone");
  assert.equal(partly.current, 1);
  const reviewing = workflowSteps(at({ images: 2, tagged: 2, models: 1, predicted: 2 }), { pid: 4, keys: 3 });
  assert.equal(reviewing.current, 4);
  for (const counts of [at(), at({ images: 2 }), at({ images: 2, tagged: 2, models: 1, predicted: 2, reviewed_cells: 1 })]) {
    const bar = workflowSteps(counts, { pid: 4, keys: 3 });
    assert.equal(STEP_KEYS[bar.current], nextStep(counts, { pid: 4, keys: 3 }).key, "one rule for both");
  }
});

test("photos no model can map count for nothing: with only those, upload full-size ones", () => {
  const p = { images: 0, unmappable: 2, tagged: 0, models: 0, predicted: 0, reviewed_cells: 0, training: false };
  const next = nextStep(p, { pid: 3 });
  assert.equal(next.key, "upload");
  assert.match(next.text, /No model can map the 2 photos/);
  const mapped = { ...p, images: 2, tagged: 2, models: 1, predicted: 2 };
  assert.equal(nextStep(mapped, { pid: 3 }).key, "review", "two of two mappable photos predicted");
});
