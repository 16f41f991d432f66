// The pure parts of data.js: the review order, neighbours along it, the near-chance check.
import { test } from "node:test";
import assert from "node:assert/strict";
import { queueOrder, neighbours, nearChance, noveltyWarning } from "../../../frontend/js/data.js";

test("queueOrder puts the queue first, in the server's ranking, then the rest in the gallery's order", () => {
  const queue = { items: [{ image_id: 7 }, { image_id: 3 }] };
  assert.deepEqual(queueOrder(queue, [1, 3, 5, 7, 9]), { ids: [7, 3, 1, 5, 9], queued: 2 });
});

test("queueOrder without a queue (no predictions, or the read failed) is the gallery's order", () => {
  assert.deepEqual(queueOrder(null, [4, 2]), { ids: [4, 2], queued: 0 });
  assert.deepEqual(queueOrder({ items: [] }, [4, 2]), { ids: [4, 2], queued: 0 });
});

test("queueOrder keeps queued images the gallery does not list (yet)", () => {
  assert.deepEqual(queueOrder({ items: [{ image_id: 8 }] }, [1]), { ids: [8, 1], queued: 1 });
});

test("neighbours are the images either side; none past the ends or for an image not in the order", () => {
  assert.deepEqual(neighbours([5, 6, 7], 6), { index: 1, prev: 5, next: 7 });
  assert.deepEqual(neighbours([5, 6, 7], 5), { index: 0, prev: null, next: 6 });
  assert.deepEqual(neighbours([5, 6, 7], 7), { index: 2, prev: 6, next: null });
  assert.deepEqual(neighbours([5, 6, 7], 9), { index: -1, prev: null, next: null });
});

test("nearChance flags confidences close to a guess among the classes", () => {
  assert.deepEqual(nearChance([0.34, 0.36], 3), { mean: 0.35, chance: 1 / 3 });
  assert.equal(nearChance([0.9, 0.95], 3), null);
  assert.equal(nearChance([], 3), null);
  assert.equal(nearChance([0.5], 1), null);
  assert.equal(nearChance([Number.NaN, 0.9], 3), null, "non-numbers are left out");
});

test("noveltyWarning speaks only for a flagged photo, in percent of the training photos", () => {
  assert.equal(noveltyWarning(null), null, "predictions stored before it was measured");
  assert.equal(noveltyWarning({ status: "unknown", flagged: false, percentile: null }), null);
  assert.equal(noveltyWarning({ status: "typical", flagged: false, percentile: 60, threshold_percentile: 99 }), null);
  const beyond = noveltyWarning({ status: "unusual", flagged: true, percentile: 100, threshold_percentile: 99 });
  assert.match(beyond, /than any of them/);
  const near = noveltyWarning({ status: "unusual", flagged: true, percentile: 99.6, threshold_percentile: 99 });
  assert.match(near, /than 99 % of them/);
});
