// The cover report's image counts: made once, so "in N images" and "mean of N images"
// agree, with the photos no model can map left out of both.
import { test } from "node:test";
import assert from "node:assert/strict";
import { coverCounts, coverMeanText, seagrassCover } from "../../../frontend/js/cover.js";
import { unmappableText } from "../../../frontend/js/unmappable.js";

const classes = [{ name: "Background" }, { name: "Strappy" }];
const row = (id, cover, extra = {}) => ({
  image_id: String(id), image: `IMG_${id}.jpg`, cannot_map: "",
  cover_pct_Background: cover === null ? "" : String(100 - cover), cover_pct_Strappy: cover === null ? "" : String(cover), ...extra,
});

test("a photo no model can map counts in neither the cells' images nor the mean", () => {
  const images = [row(1, 40), row(2, 60), row(3, null, { cannot_map: "Too small to map: 1x1 px" })];
  const counts = coverCounts(images, classes);
  assert.deepEqual([counts.mapped.length, counts.withCover.length, counts.unmappable.length], [2, 2, 1]);
  assert.equal(coverMeanText(counts, "Background"), "mean of 2 images, all classes but Background");
  assert.equal(seagrassCover(images[0], classes), 40);
});

test("mapped photos without labelled cells yet are named, so the two counts still agree", () => {
  const counts = coverCounts([row(1, 40), row(2, null), row(3, null)], classes);
  assert.equal(coverMeanText(counts, "Background"), "mean of 1 of 3 images (2 without labelled cells yet), all classes but Background");
  assert.equal(coverMeanText(coverCounts([row(1, 10)], classes), undefined), "mean of 1 image, all classes but the background class");
  assert.equal(coverMeanText(coverCounts([row(1, null)], classes), "Background"), "none of the 1 image has labelled cells yet");
  assert.equal(coverMeanText(coverCounts([row(1, null, { cannot_map: "Too small" })], classes), "Background"), "no photo can be mapped yet");
});

test("the note's count names photos in the plural only when there are several", () => {
  assert.equal(unmappableText(0), "");
  assert.equal(unmappableText(1), "1 photo cannot be mapped");
  assert.equal(unmappableText(2), "2 photos cannot be mapped");
});
