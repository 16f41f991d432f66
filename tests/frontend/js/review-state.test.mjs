// The review screen's decisions: sources, save state, staleness, queue position, keys.
import { test } from "node:test";
import assert from "node:assert/strict";
import * as rs from "../../../frontend/js/review-state.js";
import { UNCLASSIFIED } from "../../../frontend/js/grid-geometry.js";

const kinds = {
  seafeats: { name: "seafeats", title: "SeaFeats", artefact: "classifier" },
  clip: { name: "clip", title: "CLIP", artefact: "encoder" },
  ensemble: { name: "ensemble", title: "Ensemble", artefact: "ensemble" },
};

test("label sources: human, the kinds that predict in registry order, then unknown layers", () => {
  const layers = { seafeats: {}, mystery: {} };
  Object.defineProperty(layers, "serving", { value: {}, enumerable: true });
  assert.deepEqual(rs.labelSources(kinds, layers), [["human", "Human"], ["seafeats", "SeaFeats"], ["ensemble", "Ensemble"], ["mystery", "mystery"]]);
});

test("the first source shown is the registry's ensemble, else a member, else the human labels", () => {
  const registry = {
    seafeats: { name: "seafeats", artefact: "bundle", ensemble_member: true },
    seaclip: { name: "seaclip", artefact: "bundle", ensemble_member: true },
    ensemble: { name: "ensemble", artefact: "ensemble", ensemble_member: false },
  };
  assert.equal(rs.defaultSource(registry, { seafeats: {}, ensemble: {} }), "ensemble");
  assert.equal(rs.defaultSource(registry, { seaclip: {} }), "seaclip");
  assert.equal(rs.defaultSource(registry, {}), "human");
  // Without the registry any layer the image has comes before the human labels.
  assert.equal(rs.defaultSource({}, { serving: {}, seaclip: {} }), "seaclip");
});

test("stepping through sources skips those this image has no layer for and wraps round", () => {
  const sources = [["human", "Human"], ["seafeats", "SeaFeats"], ["seaclip", "SeaCLIP"], ["ensemble", "Ensemble"]];
  const keys = rs.shownSources(sources, { seafeats: {}, ensemble: {} });
  assert.deepEqual(keys, ["human", "seafeats", "ensemble"]);
  assert.equal(rs.stepSource(keys, "ensemble"), "human");
  assert.equal(rs.stepSource(keys, "human", false), "ensemble");
  assert.equal(rs.stepSource(keys, "seafeats", true), "ensemble");
});

test("labels are named for people", () => {
  const classes = [{ name: "Dense" }];
  assert.equal(rs.labelName(classes, 0), "Dense");
  assert.equal(rs.labelName(classes, null), "unreviewed");
  assert.equal(rs.labelName(classes, UNCLASSIFIED), "Unclassified");
  assert.equal(rs.labelName(classes, 4), "4");
});

test("a cell is described with its review and each model's label and confidence", () => {
  const classes = [{ name: "Bare" }, { name: "Dense" }];
  const layers = { seafeats: { name: "SeaFeats #3", labels: [0, 1], conf: [0.5, 0.875] } };
  const sources = rs.labelSources(kinds, layers);
  assert.equal(rs.cellDescription(1, { cols: 2, label: null, layers, classes, sources }), "Row 1, column 2, unreviewed, SeaFeats #3: Dense 88%");
  assert.equal(rs.cellDescription(0, { cols: 2, label: 1, layers: {}, classes, sources }), "Row 1, column 1, reviewed: Dense");
});

test("the save state says saving, out of date (and that a save merges), unsaved, or saved", () => {
  assert.deepEqual(rs.saveStatus({ saving: true, stale: "x", dirty: 3 }), { className: "save-state ", text: "Saving…" });
  assert.deepEqual(rs.saveStatus({ saving: false, stale: "another reviewer saved (version 9)", dirty: 1 }),
    { className: "save-state stale", text: "Out of date: another reviewer saved (version 9); saving merges your 1 change" });
  assert.equal(rs.saveStatus({ saving: false, stale: "saved elsewhere (version 2)", dirty: 0 }).text, "Out of date: saved elsewhere (version 2)");
  assert.deepEqual(rs.saveStatus({ saving: false, stale: null, dirty: 2 }), { className: "save-state dirty", text: "2 unsaved changes" });
  assert.deepEqual(rs.saveStatus({ saving: false, stale: null, dirty: 0 }), { className: "save-state saved", text: "Saved" });
});

test("who saved first: this user in another tab, another reviewer, or nobody known", () => {
  const me = { id: 5 };
  assert.equal(rs.savedByText({ saved_by: 5 }, me), "You saved this image in another tab or window");
  assert.equal(rs.savedByText({ saved_by: 6 }, me), "Another reviewer saved this image");
  assert.equal(rs.savedByText({ saved_by: null }, me), "This image was saved elsewhere");
  assert.equal(rs.staleText({ saved_by: 5, version: 3 }, me), "saved in your other tab (version 3)");
  assert.equal(rs.staleText({ saved_by: 6, version: 3 }, null), "another reviewer saved (version 3)");
  assert.equal(rs.staleText({ version: 3 }, me), "saved elsewhere (version 3)");
});

test("the position says where in the queue, or in the whole order past it", () => {
  assert.deepEqual(rs.queuePosition({ index: 1 }, 4, 10), { text: "Queue 2 / 4", title: "Position in the review queue: images the models are least sure about come first" });
  assert.deepEqual(rs.queuePosition({ index: 6 }, 4, 10), { text: "7 / 10", title: "" });
  assert.deepEqual(rs.queuePosition({ index: -1 }, 4, 10), { text: "", title: "" });
});

test("queue reasons in words, and only the uncertain cells inside this grid", () => {
  const item = { disagreements: 1, cells: [{ row: 0, col: 0 }, { row: 5, col: 0 }, { row: 1, col: 8 }] };
  assert.equal(rs.reasonText({ code: "for_scoring" }, item), "for scoring: not used to train");
  assert.equal(rs.reasonText({ code: "contradicts_label" }, item), "contradicts its label");
  assert.equal(rs.reasonText({ code: "models_disagree" }, item), "models disagree on 1 cell");
  assert.equal(rs.reasonText({ code: "models_disagree" }, { disagreements: 3 }), "models disagree on 3 cells");
  assert.equal(rs.reasonText({ code: "new_kind_of_reason" }, item), "new kind of reason");
  assert.deepEqual(rs.queueSpots(item, 5, 8), [{ row: 0, col: 0 }]);
});

test("the zoom level reads Fitted, or the share of the original's detail on screen", () => {
  const opts = { stageWidth: 800, imageWidth: 3200, dpr: 2, maxScale: 8 };
  assert.deepEqual(rs.zoomStatus(1, opts), { text: "Fitted", atFit: true, atMax: false });
  assert.deepEqual(rs.zoomStatus(2, opts), { text: "100% of full detail", atFit: false, atMax: false });
  assert.equal(rs.zoomStatus(8, opts).atMax, true);
});

test("arrow keys move the grid cursor and stop at the edges", () => {
  assert.equal(rs.gridMove("ArrowRight", 0, 2, 3), 1);
  assert.equal(rs.gridMove("ArrowDown", 1, 2, 3), 4);
  assert.equal(rs.gridMove("ArrowDown", 4, 2, 3), 4);
  assert.equal(rs.gridMove("ArrowLeft", 3, 2, 3), 3);
  assert.equal(rs.gridMove("ArrowUp", 2, 2, 3), 2);
  assert.equal(rs.gridMove(" ", 2, 2, 3), null);
});

const key = (k, mods = {}) => rs.reviewKeyAction({ key: k, ctrlKey: false, metaKey: false, altKey: false, shiftKey: false, ...mods }, { unclassified: false });

test("review keys: Ctrl+S saves, Ctrl+Z undoes, Ctrl+Shift+Z and Ctrl+Y redo", () => {
  assert.deepEqual(key("s", { ctrlKey: true }), { action: "save", prevent: true });
  assert.deepEqual(key("S", { metaKey: true }), { action: "save", prevent: true });
  assert.deepEqual(key("z", { ctrlKey: true }), { action: "undo", prevent: true });
  assert.deepEqual(key("Z", { ctrlKey: true, shiftKey: true }), { action: "redo", prevent: true });
  assert.deepEqual(key("y", { ctrlKey: true }), { action: "redo", prevent: true });
});

test("review keys leave other browser shortcuts alone", () => {
  assert.equal(key("c", { ctrlKey: true }), null);
  assert.equal(key("1", { altKey: true }), null);
  assert.equal(key("q"), null);
});

test("review keys: digits pick a class, u Unclassified only where allowed (else it says why)", () => {
  assert.deepEqual(key("3"), { action: "pick", arg: 2, prevent: true });
  assert.deepEqual(key("u"), { action: "unclassifiedOff" });
  const allowed = rs.reviewKeyAction({ key: "u" }, { unclassified: true });
  assert.deepEqual(allowed, { action: "pick", arg: UNCLASSIFIED });
});

test("review keys for the view, the navigation and the model labels", () => {
  const cases = {
    h: "toggleGrid", m: "togglePan", "+": "zoomIn", "=": "zoomIn", "-": "zoomOut", 0: "fit",
    n: "next", PageDown: "next", p: "prev", PageUp: "prev", a: "acceptAbove", A: "acceptAll", v: "nextSource",
  };
  for (const [k, action] of Object.entries(cases)) assert.equal(key(k).action, action, k);
  assert.equal(key("n").prevent, true, "n would otherwise type into the page");
  assert.equal(key("h").prevent, undefined);
});

test("the accept preview says how many cells, their share and the expected errors", () => {
  assert.equal(rs.acceptPreviewText({ cells: 612, share: 0.74, expectedErrors: 9.2 }, 0.9, true),
    "Accept ≥ 90%: 612 cells (74%), expected errors about 9 cells.");
  assert.equal(rs.acceptPreviewText({ cells: 1, share: 0.25, expectedErrors: 0.3 }, 0.8, true),
    "Accept ≥ 80%: 1 cell (25%), expected errors under 1 cell.");
  assert.equal(rs.acceptPreviewText({ cells: 3, share: 0.5, expectedErrors: 0.6 }, 0.8, true),
    "Accept ≥ 80%: 3 cells (50%), expected errors about 1 cell.");
  // Unchecked confidence: the number is the model's own guess, and the line says so.
  assert.match(rs.acceptPreviewText({ cells: 3, share: 0.5, expectedErrors: 2 }, 0.8, false), /not checked against reviewed photos yet/);
  assert.equal(rs.acceptPreviewText({ cells: 0, share: 0, expectedErrors: 0 }, 0.95, true), "Accept ≥ 95%: no unreviewed cell is that sure.");
});

test("a photo set aside for scoring is marked; the others are not", () => {
  assert.equal(rs.scoringNote(false), null);
  assert.equal(rs.scoringNote(undefined), null);
  const note = rs.scoringNote(true);
  assert.equal(note.title, "For scoring: not used to train");
  assert.match(note.text, /never learn from this photo/);
});
