// splitBounds must split exactly as ml/grid.py's split_bounds (numpy's array_split): the
// first length % parts chunks are one longer. The cases are tests/ml/test_grid.py's,
// with uneven ones beside them; tests/frontend/test_grid_split.py checks many more
// against numpy itself.
import { test } from "node:test";
import assert from "node:assert/strict";
import { splitBounds, UNCLASSIFIED } from "../../../frontend/js/grid-geometry.js";

const NUMPY = {
  "470/5": [[0, 94], [94, 188], [188, 282], [282, 376], [376, 470]],
  "904/8": [[0, 113], [113, 226], [226, 339], [339, 452], [452, 565], [565, 678], [678, 791], [791, 904]],
  "4624/8": [[0, 578], [578, 1156], [1156, 1734], [1734, 2312], [2312, 2890], [2890, 3468], [3468, 4046], [4046, 4624]],
  "7/3": [[0, 3], [3, 5], [5, 7]],
  "5/5": [[0, 1], [1, 2], [2, 3], [3, 4], [4, 5]],
  "10/4": [[0, 3], [3, 6], [6, 8], [8, 10]],
};

for (const [key, expected] of Object.entries(NUMPY)) {
  test(`splitBounds(${key.replace("/", ", ")}) matches numpy's array_split`, () => {
    const [length, parts] = key.split("/").map(Number);
    assert.deepEqual(splitBounds(length, parts), expected);
  });
}

test("splitBounds covers the range once, with chunks at most one apart in size", () => {
  for (const [length, parts] of [[2600, 5], [471, 5], [1, 1], [99, 7]]) {
    const bounds = splitBounds(length, parts);
    assert.equal(bounds.length, parts);
    assert.equal(bounds[0][0], 0);
    assert.equal(bounds.at(-1)[1], length);
    for (let i = 1; i < parts; i++) assert.equal(bounds[i][0], bounds[i - 1][1]);
    const sizes = bounds.map(([a, b]) => b - a);
    assert.ok(Math.max(...sizes) - Math.min(...sizes) <= 1);
    assert.deepEqual(sizes, sizes.slice().sort((a, b) => b - a), "longer chunks come first");
  }
});

test("a hidden cell's label is the server's UNCLASSIFIED (-1)", () => {
  assert.equal(UNCLASSIFIED, -1);
});
