// The upload screen's decisions: which files are sent, batches, outcomes, progress.
import { test } from "node:test";
import assert from "node:assert/strict";
import * as us from "../../../frontend/js/upload-state.js";

const classByName = new Map([["dense", 1], ["bare", 0]]);
const file = (size = 10) => ({ size });
const item = (state, extra = {}) => ({ file: file(100), path: "x.jpg", state, loaded: 0, ...extra });

test("a chosen photo waits to be sent; its folder names its class when a class has that name", () => {
  const it = us.newItem(file(), "survey/Dense/a.JPG", { classByName, before: null });
  assert.deepEqual(it, { file: file(), path: "survey/Dense/a.JPG", state: "waiting", reason: "", loaded: 0, folderClass: 1, inFolder: true });
  assert.equal(us.newItem(file(), "survey/misc/a.jpg", { classByName }).folderClass, undefined);
  assert.equal(us.newItem(file(), "a.jpg", { classByName }).inFolder, false);
});

test("a file that is no image is skipped and not sent", () => {
  const it = us.newItem(file(), "notes.txt", { classByName });
  assert.equal(it.state, "skipped");
  assert.equal(it.reason, "not an image file type; not sent");
});

test("a file the unfinished upload sent is not sent again", () => {
  const stored = us.newItem(file(), "Dense/a.jpg", { classByName, before: { state: "stored", imageId: 7, tagged: true } });
  assert.equal(stored.state, "stored");
  assert.equal(stored.imageId, 7);
  assert.equal(stored.tagged, "before");
  assert.equal(stored.earlier, true);
  assert.equal(stored.reason, "sent earlier");
  const rejected = us.newItem(file(), "b.jpg", { classByName, before: { state: "rejected", reason: "not a photo" } });
  assert.equal(rejected.reason, "not a photo");
  assert.equal(us.newItem(file(), "c.jpg", { classByName, before: { state: "failed" } }).state, "waiting", "a failed file is sent again");
});

test("batches hold at most so many files and bytes; a bigger file goes alone", () => {
  const list = [10, 10, 10, 50, 10].map((size, i) => ({ id: i, file: file(size) }));
  const ids = (opts) => [...us.batches(list, opts)].map((b) => b.map((it) => it.id));
  assert.deepEqual(ids({ maxFiles: 2, maxBytes: 1000 }), [[0, 1], [2, 3], [4]]);
  assert.deepEqual(ids({ maxFiles: 16, maxBytes: 40 }), [[0, 1, 2], [3], [4]]);
  assert.deepEqual(ids({ maxFiles: 16, maxBytes: 1000 }), [[0, 1, 2, 3, 4]]);
  assert.deepEqual([...us.batches([], { maxFiles: 2, maxBytes: 10 })], []);
});

test("two lanes sharing one batch generator send each batch once", () => {
  const list = Array.from({ length: 7 }, (_, i) => ({ id: i, file: file() }));
  const queue = us.batches(list, { maxFiles: 2, maxBytes: 1000 });
  const sent = [];
  for (const batch of queue) {
    sent.push(batch);
    const other = queue.next();
    if (!other.done) sent.push(other.value);
  }
  assert.deepEqual(sent.flat().map((it) => it.id), [0, 1, 2, 3, 4, 5, 6]);
});

test("loaded bytes spread over a batch's files in order", () => {
  assert.deepEqual(us.spreadLoaded(25, [10, 10, 10]), [10, 10, 5]);
  assert.deepEqual(us.spreadLoaded(0, [10, 10]), [0, 0]);
  assert.deepEqual(us.spreadLoaded(99, [10, 10]), [10, 10]);
});

test("the server's outcome per file: stored, duplicate, rejected, or none (failed)", () => {
  assert.deepEqual(us.outcomeOf({ status: "STORED", image_id: 3 }), { state: "stored", reason: "", imageId: 3 });
  assert.deepEqual(us.outcomeOf({ image_id: 3 }), { state: "stored", reason: "", imageId: 3 });
  assert.deepEqual(us.outcomeOf({ status: "duplicate", image_id: 2 }), { state: "duplicate", reason: "already in this project", imageId: 2 });
  assert.deepEqual(us.outcomeOf({ status: "rejected", reason: "too big" }), { state: "rejected", reason: "too big" });
  assert.deepEqual(us.outcomeOf(undefined), { state: "failed", reason: "the server gave no outcome for this file" });
  // Stored, but too small for the grid: the reason rides along and marks the file.
  const tiny = "Too small to map: 1x1 px, but the grid of 5 rows x 8 columns needs at least 8x5 px (a pixel per cell). Upload the full-size photo.";
  assert.deepEqual(us.outcomeOf({ status: "stored", image_id: 4, unmappable_reason: tiny }), { state: "stored", reason: tiny, imageId: 4, unmappable: true });
  const results = [{ index: 1, status: "rejected" }, { status: "stored" }];
  assert.equal(us.outcomeAt(results, 1), results[0], "by the file's position in the request");
  assert.equal(us.outcomeAt([{ status: "stored" }], 0).status, "stored", "else list order");
});

test("sent ids and the images still waiting for their folder tag", () => {
  const items = [
    item("stored", { imageId: 1, folderClass: 0 }),
    item("duplicate", { imageId: 2, folderClass: 1, tagged: "before" }),
    item("rejected", { folderClass: 1 }),
    item("stored", { imageId: 4 }),
  ];
  assert.deepEqual(us.sentIds(items), [1, 2, 4]);
  assert.deepEqual(us.needsTags(items, true).map((it) => it.imageId), [1]);
  assert.deepEqual(us.needsTags(items, false), []);
  const twice = [item("stored", { imageId: 1, folderClass: 0 }), item("duplicate", { imageId: 1, folderClass: 0 })];
  assert.equal(us.folderTagTargets(twice).size, 1, "one tag per image");
});

test("folder tags are on by default only when every file in a folder is in a class folder", () => {
  const items = [item("waiting", { inFolder: true, folderClass: 1 }), item("waiting", { inFolder: true, folderClass: 0 })];
  assert.deepEqual(us.folderTagFacts(items), { matched: 2, folders: 2, allInClassFolders: true });
  items.push(item("waiting", { inFolder: true }));
  assert.equal(us.folderTagFacts(items).allInClassFolders, false);
  assert.equal(us.folderTagFacts([]).allInClassFolders, false);
});

test("progress: answered files count whole, the one sending by its bytes; skipped files not at all", () => {
  const items = [item("stored"), item("uploading", { loaded: 50 }), item("waiting"), item("skipped"), item("failed")];
  const p = us.uploadProgress(items, { running: true, untagged: 0 });
  assert.equal(p.total, 400);
  assert.equal(p.percent, 38);
  assert.equal(p.sent, 2);
  assert.equal(p.sendable, 4);
  assert.equal(p.summary, "1 stored · 1 uploading · 1 waiting · 1 skipped · 1 failed");
  assert.equal(p.canStart, false, "not while files send");
  assert.equal(p.canRetry, false);
});

test("after an upload: retry what failed, or go on to the gallery once everything is sent and tagged", () => {
  const failed = us.uploadProgress([item("stored"), item("failed")], { running: false, untagged: 0 });
  assert.equal(failed.canRetry, true);
  assert.equal(failed.done, true);
  const untagged = us.uploadProgress([item("stored", { tagged: "now" })], { running: false, untagged: 1 });
  assert.equal(untagged.done, false);
  assert.equal(untagged.canStart, true, "Upload finishes the folder tags");
  assert.equal(untagged.summary, "1 stored · 1 tagged");
  const empty = us.uploadProgress([], { running: false, untagged: 0 });
  assert.deepEqual([empty.summary, empty.done, empty.canStart], ["", false, false]);
});

test("the outcome counts leave out files an earlier try stored", () => {
  const items = [item("stored"), item("stored", { earlier: true }), item("duplicate"), item("rejected"), item("failed"), item("stored", { tagged: "now" })];
  assert.deepEqual(us.uploadOutcome(items), { stored: 2, failed: 1, duplicate: 1, rejected: 1, tagged: 1, unmappable: 0 });
});

test("stored photos no model can map are counted apart, in the outcome and the summary", () => {
  const items = [item("stored"), item("stored", { unmappable: true }), item("stored", { unmappable: true, earlier: true })];
  assert.equal(us.uploadOutcome(items).unmappable, 1, "an earlier try's file is not counted again");
  assert.equal(us.uploadOutcome(items).stored, 2);
  const p = us.uploadProgress(items, { running: false, untagged: 0 });
  assert.equal(p.summary, "3 stored · 2 cannot be mapped (too small for the grid; see why below)");
});

test("the CSV line: rows matched by any batch, problems of rows none matched", () => {
  const problems = new Map([
    ["3:bad depth", { line: 3, problem: "bad depth" }],
    ["4:no image with this filename", { line: 4, problem: "no image with this filename" }],
    ["5:bad depth", { line: 5, problem: "bad depth" }],
  ]);
  const matched = new Set([2, 5]);
  assert.equal(us.csvProgressText({ name: "meta.csv", matched, problems, rows: 4, sendingMore: true }),
    "meta.csv: 2 of 4 rows matched so far; 1 problem(s): line 3: bad depth");
  assert.equal(us.csvProgressText({ name: undefined, matched, problems, rows: 4, sendingMore: false }),
    "CSV: 2 of 4 rows matched; 2 problem(s): line 3: bad depth; line 4: no image with this filename");
});
