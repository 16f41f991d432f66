import { test } from "node:test";
import assert from "node:assert/strict";
import { confidenceText } from "../../../frontend/js/confidence.js";

test("a checked calibration says on how many cells and how far off it is", () => {
  const text = confidenceText({ checked: true, cells: 340, images: 8, ece: 0.031, ece_before: 0.42 });
  assert.match(text, /340 reviewed cells of 8 photos/);
  assert.match(text, /give or take 3\.1 points/);
  assert.match(text, /42\.0 points before/);
});

test("one photo is a photo", () => {
  assert.match(confidenceText({ checked: true, cells: 40, images: 1, ece: 0, ece_before: 0 }), /of 1 photo set/);
});

test("an unchecked calibration says why and what a confidence means until then", () => {
  const text = confidenceText({ checked: false, why: "needs at least 20 reviewed cells; 4 so far" });
  assert.match(text, /Not checked yet \(needs at least 20/);
  assert.match(text, /not how often the model is right/);
});

test("a version without a record says its maps are unchecked", () => {
  assert.match(confidenceText(undefined), /^Not checked yet/);
});
