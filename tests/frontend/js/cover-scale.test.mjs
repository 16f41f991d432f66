import { test } from "node:test";
import assert from "node:assert/strict";
import { classNames, parseEdges, scaleOf, scaleText } from "../../../frontend/js/cover-scale.js";
import { settingsChangeText } from "../../../frontend/js/cover-settings.js";

// As ui-config serves them (the server's rules and scales).
const LIMITS = {
  lowest_edge: 0, highest_edge: 100, min_bins: 2, max_bins: 10, example: "0, 10, 30, 70, 100",
  scales: [
    { key: "default", name: "Braun-Blanquet", bounds: [0, 5, 25, 50, 75, 100], classes: ["0-5", "5-25", "25-50", "50-75", "75-100"], note: "r, + and 1 are 0-5" },
    { key: "domin", name: "Domin", bounds: [0, 1, 4, 10, 25, 33, 50, 75, 90, 100], classes: [], note: "+, 1 and 2 are 0-1" },
  ],
};

test("typed edges are read as the server reads them", () => {
  assert.deepEqual(parseEdges("0, 10, 30, 70, 100", LIMITS), { bounds: [0, 10, 30, 70, 100] });
  assert.deepEqual(parseEdges(" 0 ;0.5  1,100% ", LIMITS), { bounds: [0, 0.5, 1, 100] });
  assert.deepEqual(classNames([0, 0.5, 1, 100]), ["0-0.5", "0.5-1", "1-100"]);
});

test("bad edges are refused in plain words, naming what is wrong", () => {
  const problem = (text) => parseEdges(text, LIMITS).problem;
  assert.match(problem(""), /Type the class edges in percent, such as “0, 10, 30, 70, 100”/);
  assert.match(problem("0, ten, 100"), /“ten” \(edge 2\) is not a number of percent/);
  assert.match(problem("0, -5, 100"), /“-5” \(edge 2\) is not a number/);
  assert.match(problem("0, NaN, 100"), /“NaN” \(edge 2\) is not a number/);
  assert.match(problem("0, 100"), /2 edges make 1 class; a scale has 2 to 10 classes \(3 to 11 edges\)/);
  assert.match(problem(Array.from({ length: 12 }, (_, i) => i * 9).concat(100).join(",")), /13 edges make 12 classes/);
  assert.equal(problem("5, 25, 100"), "The first edge must be 0 %, not 5.");
  assert.equal(problem("0, 25, 90"), "The last edge must be 100 %, not 90.");
  assert.match(problem("0, 50, 30, 100"), /The edges must increase: 30 comes after 50/);
  assert.match(problem("0, 30, 30, 100"), /The edge 30 comes twice/);
});

test("a scale is named: a well-known one, or the project's own", () => {
  assert.equal(scaleOf(null, LIMITS).key, "default");
  assert.equal(scaleOf([0, 1, 4, 10, 25, 33, 50, 75, 90, 100], LIMITS).key, "domin");
  assert.equal(scaleOf([0, 10, 100], LIMITS), null);
  assert.equal(scaleText(null, LIMITS), "the Braun-Blanquet scale (0-5, 5-25, 25-50, 50-75, 75-100 %), the default");
  assert.equal(scaleText([0, 10, 30, 70, 100], LIMITS), "the project's own scale (0-10, 10-30, 30-70, 70-100 %)");
});

test("a save says the scale changed, and nothing when it did not", () => {
  const before = { cover_classes: true, cover_class_bounds: null, class_groups: null };
  const after = { ...before, cover_class_bounds: [0, 10, 30, 70, 100] };
  assert.equal(settingsChangeText(before, after, LIMITS), "cover classes are now on the project's own scale (0-10, 10-30, 30-70, 70-100 %)");
  assert.equal(settingsChangeText(after, before, LIMITS), "cover classes are now on the Braun-Blanquet scale (0-5, 5-25, 25-50, 50-75, 75-100 %), the default");
  assert.equal(settingsChangeText(after, { ...after, cover_class_bounds: [0, 10, 30, 70, 100] }, LIMITS), "");
});
