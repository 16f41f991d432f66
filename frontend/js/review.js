// Review: the photo with its grid overlay; zoom into the original, paint cells (freehand
// or Shift+drag rectangles), accept model labels, undo/redo, save without a reload, and
// merge when another reviewer (or another tab of yours) saved first (409).
//
// This module is the route: it picks the image (the queue's head when none is named),
// starts the reads and hands them to the screen (review-screen.js). The decisions without
// DOM live in review-state.js and review-edits.js.

import { api } from "./api.js";
import { h } from "./ui.js";
import { mark, perf } from "./grid-overlay.js";
import { imageUrl, loadImageOrder, predictionLayers, modelKinds, reviewQueue, queueOrder, saveQueueOrder, savedQueueOrder } from "./data.js";
import { navigate } from "./state.js";
import { ReviewScreen } from "./review-screen.js";

/** Called by the router as soon as a review route is entered: the timing starts here. */
export function markOpen() {
  mark("review:open");
  delete perf.marks["review:interactive"];
  delete perf.marks["review:photo"];
}

export async function render(root, ctx) {
  const project = ctx.project;
  const imageId = ctx.params.imageId;
  if (!imageId) return openQueueHead(root, project);

  // Start the photo and every read at once; the overlay needs only the metadata.
  // The queue is not needed to become interactive: it is awaited after the first paint.
  const queuePromise = reviewQueue(project.id).catch(() => null);
  const photo = new Image();
  photo.decoding = "async";
  photo.alt = "";
  photo.src = imageUrl(imageId, "display");
  const [detail, layers, kinds] = await Promise.all([
    api.get(`/images/${imageId}`),
    predictionLayers(project.id, imageId).catch(() => ({})),
    modelKinds().catch(() => ({})),
  ]);
  if (!ctx.isCurrent()) return;
  const screen = new ReviewScreen(root, { project, me: ctx.me, imageId, detail, layers, kinds, photo });

  // Neighbours for next/previous (the queue first, then the gallery's order). A
  // remembered order keeps next/previous stable while reviewed images drop out of the
  // server's ranking.
  const queue = await queuePromise;
  let saved = savedQueueOrder(project.id);
  if (!saved.ids.includes(imageId)) {
    let gallery = await loadImageOrder(project.id);
    // A remembered order from an older gallery view may not hold this image: refresh it.
    if (!gallery.includes(imageId)) gallery = await loadImageOrder(project.id, { fresh: true });
    saved = rememberQueueOrder(project.id, queue, gallery);
  }
  screen.placeInQueue(queue, saved.ids, saved.queued);
  screen.listen();
  return () => screen.destroy();
}

/** No image named: open the review order's head (the queue, then the rest), or say there is none. */
async function openQueueHead(root, project) {
  const [queue, gallery] = await Promise.all([reviewQueue(project.id).catch(() => null), loadImageOrder(project.id)]);
  const order = rememberQueueOrder(project.id, queue, gallery).ids;
  if (!order.length) {
    root.append(h("div", { class: "empty", style: { maxWidth: "720px", margin: "40px auto" } },
      h("h2", {}, "Nothing to review yet"), h("p", {}, "Upload survey photos first."),
      h("a", { class: "btn primary", href: `#/p/${project.id}/upload` }, "Upload")));
    return;
  }
  navigate(`/p/${project.id}/review/${order[0]}`, { replace: true });
}

/** The review order, remembered for the tab with the queue's length. */
function rememberQueueOrder(pid, queue, gallery) {
  const order = queueOrder(queue, gallery);
  saveQueueOrder(pid, order);
  return order;
}
