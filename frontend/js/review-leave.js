// Leaving Review keeps the edits not yet saved (a save on the way out), says what was
// kept and offers an Undo that puts the image's previous cells back, so a stray tap on
// a phone is not kept unseen.

import { api, ApiError } from "./api.js";
import { toast } from "./ui.js";
import { leaveSummary, restoreCells } from "./review-edits.js";

// Long enough to read the message and reach for Undo.
const UNDO_MS = 12000;

/** Tell every review screen of this browser (this tab's included) that the cells changed. */
function announce(imageId, version) {
  if (!("BroadcastChannel" in window)) return;
  const channel = new BroadcastChannel("seagrass.review");
  channel.postMessage({ imageId, version });
  channel.close();
}

/**
 * Save `dirty` (cell indices) of image `imageId` with the write `body`, then offer the
 * undo. `before`: the server's rows the edits started from; `cols`: the grid's width.
 */
export async function saveOnLeave({ imageId, filename, body, dirty, before, cols }) {
  let saved;
  try {
    saved = await api.put(`/images/${imageId}/cells`, body);
  } catch (err) {
    toast(`Review changes of ${filename} not saved: ${err.message}`, "bad", { sticky: true });
    return;
  }
  announce(imageId, saved.version);
  toast(leaveSummary(dirty.length, filename), "ok", {
    ms: UNDO_MS,
    action: { label: "Undo", ariaLabel: `Undo: put back the previous cells of ${filename}`, onclick: () => undoLeave({ imageId, filename, version: saved.version, cells: restoreCells(dirty, before, cols) }) },
  });
}

async function undoLeave({ imageId, filename, version, cells }) {
  try {
    const res = await api.put(`/images/${imageId}/cells`, { base_version: version, cells });
    announce(imageId, res.version);
    toast(`Undone: ${filename} has its previous cells again`, "ok");
  } catch (err) {
    const why = err instanceof ApiError && err.status === 409
      ? "someone saved it again since; open it to see its cells"
      : err.message;
    toast(`Not undone on ${filename}: ${why}`, "bad", { sticky: true });
  }
}
