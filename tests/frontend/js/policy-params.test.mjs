// The policy card's training settings: an empty field leaves the setting to the default.
import { test } from "node:test";
import assert from "node:assert/strict";
import { trainParams } from "../../../frontend/js/policy-params.js";

test("a filled field sets its setting and keeps the stored others", () => {
  const fields = { epochs: "4", patch_size: " 32 " };
  assert.deepEqual(trainParams({ lr: 0.001 }, (key) => fields[key]), { lr: 0.001, epochs: 4, patch_size: 32 });
});

test("an empty field leaves its setting to the default, even one stored before", () => {
  const fields = { epochs: "", patch_size: "64" };
  assert.deepEqual(trainParams({ epochs: 10 }, (key) => fields[key]), { patch_size: 64 });
  assert.deepEqual(trainParams(undefined, () => null), {});
});
