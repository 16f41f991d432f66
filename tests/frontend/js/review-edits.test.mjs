// The review's cell labels: strokes, undo/redo, the batches the tools apply, the merge.
import { test } from "node:test";
import assert from "node:assert/strict";
import {
  CellEdits, labelsFromCells, displayCell, acceptChanges, acceptPreview, fillChanges, clearChanges,
  tallyLabels, majorityLabel, mergePlan, mergedLabels, cellPayload, restoreCells, leaveSummary,
} from "../../../frontend/js/review-edits.js";
import { UNCLASSIFIED } from "../../../frontend/js/grid-geometry.js";

// A 2 x 3 grid with cell (0, 1) reviewed as class 2 on the server.
function grid(onCell) {
  return new CellEdits({ n: 6, cols: 3, cells: [{ row: 0, col: 1, label: 2 }], version: 4, onCell });
}

test("labelsFromCells places the server's cells row-major, null elsewhere", () => {
  assert.deepEqual(labelsFromCells([{ row: 1, col: 0, label: 1 }, { row: 0, col: 2, label: 0 }], 6, 3), [null, null, 0, 1, null, null]);
  assert.deepEqual(labelsFromCells(undefined, 2, 1), [null, null]);
});

test("a stroke is one undo step; redo repeats it; a new stroke drops the redo", () => {
  const changed = [];
  const e = grid((i) => changed.push(i));
  assert.deepEqual(e.edits, e.base);
  e.beginStroke();
  e.paint(0, 1);
  e.paint(1, 1);
  e.paint(1, 1); // no change, not recorded
  e.endStroke();
  assert.deepEqual(changed, [0, 1]);
  assert.deepEqual(e.dirty(), [0, 1]);
  assert.equal(e.undo(), true);
  assert.deepEqual(e.edits, [null, 2, null, null, null, null]);
  assert.deepEqual(e.dirty(), []);
  assert.equal(e.redo(), true);
  assert.deepEqual(e.edits.slice(0, 2), [1, 1]);
  e.undo();
  e.applyBatch([[5, 0]]);
  assert.equal(e.redo(), false, "a new stroke clears what could be redone");
  assert.equal(e.undo(), true);
  assert.equal(e.undo(), false, "the undone first stroke is all history held");
});

test("an empty stroke leaves no undo step; painting outside a stroke is not recorded", () => {
  const e = grid();
  e.beginStroke();
  e.endStroke();
  e.paint(3, 1);
  assert.equal(e.undoStack.length, 0);
  assert.deepEqual(e.dirty(), [3]);
});

test("a cancelled stroke is undone and leaves no history", () => {
  const e = grid();
  e.beginStroke();
  e.paint(0, 1);
  e.paint(1, UNCLASSIFIED);
  e.cancelStroke();
  assert.deepEqual(e.edits, e.base);
  assert.equal(e.stroke, null);
  assert.equal(e.undo(), false);
});

test("adoptServer takes a save's cells and version, or a 409's current ones", () => {
  const e = grid();
  e.adoptServer({ version: 5, cells: [{ row: 1, col: 2, label: 0 }] });
  assert.equal(e.version, 5);
  assert.deepEqual(e.base, [null, null, null, null, null, 0]);
  e.adoptServer({ current: { version: 6, cells: [] } });
  assert.equal(e.version, 6);
  assert.deepEqual(e.base, new Array(6).fill(null));
  e.adoptServer({ detail: "no cells here" });
  assert.equal(e.version, 6, "an answer without cells changes nothing");
});

test("replaceAll shows new labels without history", () => {
  const e = grid();
  e.applyBatch([[0, 1]]);
  e.replaceAll([0, 0, 0, null, null, null]);
  assert.deepEqual(e.edits, [0, 0, 0, null, null, null]);
  assert.equal(e.undo(), false);
});

const layer = { labels: [0, 1, 2, 0, 1, 2], conf: [0.95, 0.8, 0.79, 0.5, 0.99, 0.81], modelVersionId: 12 };

test("displayCell draws the review where there is one, else the layer's suggestion", () => {
  assert.deepEqual(displayCell(2, layer, 1), { label: 2, reviewed: true, conf: 0.8 });
  assert.deepEqual(displayCell(null, layer, 1), { label: 1, reviewed: false, conf: 0.8 });
  assert.deepEqual(displayCell(null, undefined, 1), { label: null, reviewed: false, conf: null });
  assert.deepEqual(displayCell(UNCLASSIFIED, undefined, 1), { label: UNCLASSIFIED, reviewed: true, conf: null });
});

test("accepting at a threshold takes the unreviewed cells the layer is at least that sure of", () => {
  const edits = [null, null, null, null, 2, null];
  assert.deepEqual(acceptChanges(edits, layer, 0.8), [[0, 0], [1, 1], [5, 2]]);
  assert.equal(acceptChanges(edits, layer, 0).length, 5, "accept all: every unreviewed cell");
  assert.deepEqual(acceptChanges(edits, layer, 0.999), []);
});

test("fill sets every unreviewed cell; clear unreviews every reviewed one", () => {
  const edits = [null, 1, UNCLASSIFIED, null];
  assert.deepEqual(fillChanges(edits, 3), [[0, 3], [3, 3]]);
  assert.deepEqual(clearChanges(edits), [[1, null], [2, null]]);
});

test("tallyLabels counts classes, and hidden cells as reviewed but no class", () => {
  assert.deepEqual(tallyLabels([0, 0, 2, UNCLASSIFIED, null], 3), { counts: [2, 0, 1], reviewed: 4, hidden: 1 });
});

test("majorityLabel is the class most cells show, null when none shows one", () => {
  assert.equal(majorityLabel([1, 2, 2, null, UNCLASSIFIED], 3), 2);
  assert.equal(majorityLabel([0, 1], 3), 0, "a tie goes to the first class");
  assert.equal(majorityLabel([null, UNCLASSIFIED, 7], 3), null);
});

test("mergePlan tells cells only they changed from cells we both changed differently", () => {
  const base = [0, 0, 0, 0, null];
  const edits = [1, 0, 2, 0, 1]; // we changed 0, 2 and 4
  const theirs = [2, 1, 2, 0, 1]; // they changed 0, 1, 2 and 4
  assert.deepEqual(mergePlan(base, edits, theirs), { conflicts: [0], theirOnly: [1] });
});

test("mergedLabels takes theirs where only they changed and where the reviewer chose theirs", () => {
  const edits = [1, 0, 5, 6];
  const theirs = [2, 1, 7, 8];
  const plan = { conflicts: [0, 2], theirOnly: [1] };
  assert.deepEqual(mergedLabels(edits, theirs, plan, (i) => i === 2, false), [1, 1, 7, 6]);
  assert.deepEqual(mergedLabels(edits, theirs, plan, () => false, true), theirs, "take all of theirs");
  assert.deepEqual(edits, [1, 0, 5, 6], "the working copy is not changed in place");
});

test("cellPayload says which model version suggested a label accepted unchanged", () => {
  const edits = [0, 2, null];
  const accepted = cellPayload(0, { edits, cols: 3, layer, acceptedFrom: layer });
  assert.deepEqual(accepted, { row: 0, col: 0, label: 0, source: "human", from_prediction: true, model_version_id: 12 });
  const repainted = cellPayload(1, { edits, cols: 3, layer, acceptedFrom: layer });
  assert.equal(repainted.from_prediction, false, "a label the layer does not suggest is the reviewer's own");
  const notAccepted = cellPayload(0, { edits, cols: 3, layer, acceptedFrom: null });
  assert.equal(notAccepted.model_version_id, null);
  assert.deepEqual(cellPayload(2, { edits, cols: 3, layer: undefined, acceptedFrom: null }),
    { row: 0, col: 2, label: null, source: "human", from_prediction: false, model_version_id: null });
});

test("restoreCells: the undo of a save on leaving puts back the rows the edits started from", () => {
  const before = [
    { row: 0, col: 1, label: 2, source: "human", from_prediction: true, model_version_id: 7 },
    { row: 1, col: 0, label: 0, source: "model", from_prediction: false, model_version_id: null },
  ];
  // Cells 1 (row 0 col 1) and 3 (row 1 col 0) had labels; cell 2 was unreviewed.
  const writes = restoreCells([1, 2, 3], before, 3);
  assert.deepEqual(writes, [
    { row: 0, col: 1, label: 2, source: "human", from_prediction: true, model_version_id: 7 },
    { row: 0, col: 2, label: null, source: "human", from_prediction: false, model_version_id: null },
    { row: 1, col: 0, label: 0, source: "model", from_prediction: false, model_version_id: null },
  ]);
  assert.deepEqual(restoreCells([0], [], 3), [{ row: 0, col: 0, label: null, source: "human", from_prediction: false, model_version_id: null }]);
});

test("CellEdits keeps the server's rows behind its base, also after a save", () => {
  const first = [{ row: 0, col: 0, label: 1, source: "human" }];
  const e = new CellEdits({ n: 4, cols: 2, cells: first });
  assert.deepEqual(e.baseCells, first);
  const next = [{ row: 1, col: 1, label: 0, source: "human" }];
  e.adoptServer({ version: 2, cells: next });
  assert.deepEqual(e.baseCells, next);
  assert.equal(e.version, 2);
});

test("leaveSummary says how many cells were saved on which photo", () => {
  assert.equal(leaveSummary(3, "IMG_0012.jpg"), "Saved 3 cells on IMG_0012.jpg");
  assert.equal(leaveSummary(1, "IMG_0012.jpg"), "Saved 1 cell on IMG_0012.jpg");
});

test("acceptPreview counts the cells accepting would take and sums 1 - p over them", () => {
  // Six cells; cell 1 is reviewed, so it is neither accepted nor counted.
  const edits = [null, 2, null, null, null, null];
  const layer = { labels: [0, 1, 1, 2, 0, 3], conf: [0.95, 0.99, 0.9, 0.6, 0.8, 0.5] };
  const at90 = acceptPreview(edits, layer, 0.9);
  assert.equal(at90.cells, 2); // cells 0 and 2 (0.9 counts: "at least")
  assert.equal(at90.share, 2 / 6);
  assert.ok(Math.abs(at90.expectedErrors - (0.05 + 0.1)) < 1e-12);
  assert.equal(at90.cells, acceptChanges(edits, layer, 0.9).length);
  const all = acceptPreview(edits, layer, 0);
  assert.equal(all.cells, 5);
  assert.ok(Math.abs(all.expectedErrors - (0.05 + 0.1 + 0.4 + 0.2 + 0.5)) < 1e-12);
  assert.deepEqual(acceptPreview(edits, layer, 0.999), { cells: 0, share: 0, expectedErrors: 0 });
});
