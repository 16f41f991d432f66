// The gallery's state: filters, sorting, selection, keys, tiles.
import { test } from "node:test";
import assert from "node:assert/strict";
import * as gs from "../../../frontend/js/gallery-state.js";

const img = (id, extra = {}) => ({ id, original_filename: `IMG_${id}.jpg`, label: null, cells_reviewed: 0, review_state: "none", site: null, ...extra });

test("filters come back from what the tab remembered, defaults for the rest", () => {
  assert.deepEqual(gs.restoreFilters({}), { filters: { tag: "", review: "", site: "", filename: "", confMax: "" }, sortKey: "upload" });
  assert.deepEqual(gs.restoreFilters({ tag: "2", sort: "site" }).sortKey, "site");
  assert.equal(gs.hasFilter(gs.restoreFilters({}).filters), false);
  assert.equal(gs.hasFilter(gs.restoreFilters({ site: "North" }).filters), true);
});

test("the list query holds only the filters set; a confidence cap becomes an uncertainty floor", () => {
  const none = gs.restoreFilters({}).filters;
  assert.deepEqual(gs.listQuery(none), {});
  assert.deepEqual(gs.listQuery({ ...none, tag: "unlabelled" }), { unlabelled: true });
  assert.deepEqual(gs.listQuery({ tag: "0", review: "partly", site: "N", filename: "IMG", confMax: "0.7" }),
    { label: "0", review: "partly", site: "N", filename: "IMG", uncertainty_min: "0.30" });
});

test("sorts: file names compare numerically, unknown confidence and no site go last", () => {
  const all = [img(1, { original_filename: "IMG_10.jpg", site: "B" }), img(2, { original_filename: "IMG_9.jpg" }), img(3, { original_filename: "IMG_100.jpg", site: "A" })];
  const ids = (key, conf = new Map()) => gs.sortedView(all, key, conf).map((it) => it.id);
  assert.deepEqual(ids("upload"), [1, 2, 3]);
  assert.deepEqual(ids("newest"), [3, 2, 1]);
  assert.deepEqual(ids("filename"), [2, 1, 3]);
  assert.deepEqual(ids("site"), [3, 1, 2]);
  assert.deepEqual(ids("uncertain", new Map([[1, 0.9], [3, 0.4]])), [3, 1, 2]);
  assert.deepEqual(ids("no such sort"), [1, 2, 3]);
  assert.deepEqual(all.map((it) => it.id), [1, 2, 3], "the loaded list keeps its order");
});

test("shared file names and the site list", () => {
  const all = [img(1, { original_filename: "a.jpg", site: "S" }), img(2, { original_filename: "a.jpg", site: "N" }), img(3, { site: "S" })];
  assert.deepEqual([...gs.sharedFileNames(all)], ["a.jpg"]);
  assert.deepEqual(gs.siteNames(all), ["N", "S"]);
});

test("the count line says how many show, whether more are loading, and how many are tagged", () => {
  assert.equal(gs.countText(1, true, 0), "1 image · 0 tagged");
  assert.equal(gs.countText(12, false, 3), "12 images so far… · 3 tagged");
});

test("the photos no model can map are listed with why", () => {
  const reason = "Too small to map: 1x1 px, but the grid of 5 rows x 8 columns needs at least 8x5 px (a pixel per cell). Upload the full-size photo.";
  const whole = [img(1, { label: 0 }), img(3, { unmappable: "too_small", unmappable_reason: reason }), img(4, { unmappable: "unreadable" })];
  assert.deepEqual(gs.unmappablePhotos(whole), [
    { id: 3, name: "IMG_3.jpg", reason },
    { id: 4, name: "IMG_4.jpg", reason: "no model can map it" },
  ]);
  assert.deepEqual(gs.unmappablePhotos([]), []);
});

test("a tile of a photo no model can map says so where its confidence would be", () => {
  const opts = { classes: [{ name: "Dense", colour: "#009E73" }], conf: new Map([[5, 0.9]]), confModel: null, sharedNames: new Set(), total: 40 };
  const plain = gs.tileFacts(img(5), opts);
  const tiny = gs.tileFacts(img(5, { unmappable: "too_small", unmappable_reason: "Too small to map: 1x1 px" }), opts);
  assert.equal(plain.conf, "conf 90%");
  assert.equal(tiny.conf, "cannot map");
  assert.equal(tiny.confTitle, "Too small to map: 1x1 px");
  assert.match(tiny.ariaLabel, /cannot be mapped$/);
  assert.notEqual(tiny.sig, plain.sig, "a new mark repaints the tile");
});

test("grid metrics fill the width with tiles at least the minimum wide", () => {
  const m = gs.gridMetrics(1000);
  assert.equal(m.cols, 7);
  assert.ok(m.tileW >= gs.MIN_TILE);
  assert.equal(m.cols * m.tileW + (m.cols - 1) * gs.GAP, 1000);
  assert.equal(gs.gridMetrics(50).cols, 1, "never fewer than one column");
});

test("the visible range holds the rows in view and two either side", () => {
  assert.deepEqual(gs.visibleRange({ top: 0, height: 300, rowH: 100, cols: 4, total: 100 }), [0, 20]);
  assert.deepEqual(gs.visibleRange({ top: 1000, height: 300, rowH: 100, cols: 4, total: 100 }), [32, 60]);
  assert.deepEqual(gs.visibleRange({ top: 1000, height: 300, rowH: 100, cols: 4, total: 50 }), [32, 50]);
});

test("tile facts: tag, review badge, folder for shared names, confidence", () => {
  const classes = [{ name: "Dense", colour: "#009E73" }];
  const opts = { classes, conf: new Map([[1, 0.42]]), confModel: { label: "Ensemble #3" }, sharedNames: new Set(["a.jpg"]), total: 40 };
  const f = gs.tileFacts(img(1, { label: 0, original_filename: "a.jpg", folder: "reef", review_state: "reviewed", cells_reviewed: 40 }), opts);
  assert.equal(f.label, classes[0]);
  assert.equal(f.badgeClass, "badge ok");
  assert.equal(f.badgeText, "✓ 40/40");
  assert.equal(f.badgeTitle, "Reviewed: 40 of 40 cells");
  assert.equal(f.name, "reef/a.jpg");
  assert.equal(f.conf, "conf 42%");
  assert.equal(f.confTitle, "Confidence of Ensemble #3");
  assert.equal(f.ariaLabel, "reef/a.jpg, tagged Dense, Reviewed");
  const g = gs.tileFacts(img(2, { folder: "reef" }), opts);
  assert.equal(g.name, "IMG_2.jpg", "a unique name needs no folder");
  assert.equal(g.nameTitle, "reef/IMG_2.jpg");
  assert.equal(g.badgeClass, "badge neutral");
  assert.equal(g.conf, "conf –");
  assert.equal(g.confTitle, "No prediction yet");
  assert.notEqual(gs.tileFacts(img(2, { label: 0 }), opts).sig, g.sig, "a new tag repaints the tile");
});

test("selection: focus moves inside the view, Shift extends from the anchor", () => {
  const view = [img(1), img(2), img(3), img(4)];
  const s = new gs.Selection();
  assert.equal(s.moveFocus([], 2), false, "nothing to focus in an empty view");
  s.moveFocus(view, 1);
  s.moveFocus(view, 9, true);
  assert.equal(s.focus, 3);
  assert.deepEqual([...s.selected].sort(), [2, 3, 4]);
  s.moveFocus(view, -5);
  assert.equal(s.anchor, 0);
  s.toggle(2);
  assert.deepEqual([...s.selected].sort(), [3, 4]);
  s.selectAll(view);
  assert.equal(s.selected.size, 4);
});

test("tag targets: the selection when asked or when focus is in it, else the focused image", () => {
  const view = [img(1), img(2), img(3)];
  const s = new gs.Selection();
  assert.deepEqual(s.targets([], false), []);
  s.focusOn(0);
  assert.deepEqual(s.targets(view, true).map((it) => it.id), [1]);
  s.selected = new Set([2, 3]);
  assert.deepEqual(s.targets(view, true).map((it) => it.id), [2, 3]);
  assert.deepEqual(s.targets(view, false).map((it) => it.id), [1], "focus outside the selection tags the focused image");
  s.focusOn(1);
  assert.deepEqual(s.targets(view, false).map((it) => it.id), [2, 3]);
});

test("focus follows its image into a new order, else stays in range", () => {
  const s = new gs.Selection();
  s.focus = 2;
  s.follow([img(3), img(2), img(1)], 1);
  assert.equal(s.focus, 2);
  s.follow([img(9)], 5);
  assert.equal(s.focus, 0);
});

test("navigation keys and tag keys", () => {
  const at = { focus: 5, cols: 4, perPage: 12, total: 30 };
  assert.equal(gs.navigationTarget("ArrowDown", at), 9);
  assert.equal(gs.navigationTarget("ArrowUp", at), 1);
  assert.equal(gs.navigationTarget("PageUp", at), -7, "moveFocus keeps it inside the view");
  assert.equal(gs.navigationTarget("End", at), 29);
  assert.equal(gs.navigationTarget("x", at), null);
  assert.equal(gs.tagKeyLabel("1", 3), 0);
  assert.equal(gs.tagKeyLabel("0", 3), null, "0 clears the tag");
  assert.equal(gs.tagKeyLabel("4", 3), undefined, "no fourth class");
  assert.equal(gs.tagKeyLabel("a", 3), undefined);
});
