// The upload screen's decisions without the DOM: which chosen files are sent (and which
// an unfinished upload already sent), how they are cut into batches, what the server's
// answer means for each file, the progress and the words that report it.

import { plural } from "./words.js";

export const IMAGE_EXT = /\.(jpe?g|png|tiff?|webp|bmp|gif|heic)$/i;
// States of a file the server has answered for (its bytes count as sent).
const ANSWERED = ["stored", "duplicate", "rejected"];
// States of a file the project now holds.
const HELD = ["stored", "duplicate"];

/**
 * A chosen file as an upload item: {file, path, state, reason, loaded, folderClass,
 * inFolder}, plus imageId/tagged/earlier when the unfinished upload `remembered` (its
 * entry, `before`) already sent it. `classByName`: lower-case class name -> index.
 */
export function newItem(file, path, { classByName, before }) {
  const parts = path.split("/");
  const base = parts[parts.length - 1];
  const folderClass = parts.length > 1 ? classByName.get(parts[parts.length - 2].toLowerCase()) : undefined;
  const it = { file, path, state: "waiting", reason: "", loaded: 0, folderClass, inFolder: parts.length > 1 };
  if (!IMAGE_EXT.test(base)) {
    it.state = "skipped";
    it.reason = "not an image file type; not sent";
  } else if (before && ANSWERED.includes(before.state)) {
    // Sent by the unfinished upload: not sent again; still tagged below if needed.
    it.state = before.state;
    it.imageId = before.imageId;
    it.tagged = before.tagged ? "before" : null;
    it.earlier = true;
    it.reason = before.state === "rejected" ? before.reason : "sent earlier";
  }
  return it;
}

/** Batches of at most `maxFiles` files and `maxBytes` bytes (a bigger file goes alone). */
export function* batches(list, { maxFiles, maxBytes }) {
  let batch = [];
  let bytes = 0;
  for (const it of list) {
    if (batch.length && (batch.length >= maxFiles || bytes + it.file.size > maxBytes)) {
      yield batch;
      batch = [];
      bytes = 0;
    }
    batch.push(it);
    bytes += it.file.size;
  }
  if (batch.length) yield batch;
}

/** Multipart sends the files in order: the bytes of each of `sizes` that `loaded` covers. */
export function spreadLoaded(loaded, sizes) {
  let rest = loaded;
  return sizes.map((size) => {
    const part = Math.max(0, Math.min(size, rest));
    rest -= size;
    return part;
  });
}

/** {state, reason, imageId} of a file from the server's outcome `r` (none: failed); imageId
 *  only where the project holds the file. */
export function outcomeOf(r) {
  if (!r) return { state: "failed", reason: "the server gave no outcome for this file" };
  const status = String(r.status ?? "stored").toLowerCase();
  if (status === "duplicate") return { state: "duplicate", reason: r.reason || "already in this project", imageId: r.image_id };
  if (status === "rejected") return { state: "rejected", reason: r.reason || "rejected" };
  // Stored, but no model can map it (too small for the grid): the reason says so.
  if (r.unmappable_reason) return { state: "stored", reason: r.unmappable_reason, imageId: r.image_id, unmappable: true };
  return { state: "stored", reason: "", imageId: r.image_id };
}

/** The server's outcome for the i-th file of a batch: by its position in the request, else list order. */
export function outcomeAt(results, i) {
  return results.find((x) => x.index === i) ?? results[i];
}

/** The ids of the files in `list` that the project now holds (new or already there). */
export function sentIds(list) {
  return list.filter((it) => HELD.includes(it.state) && it.imageId).map((it) => it.imageId);
}

/** Sent images (this time or by an earlier try) still missing their folder tag. */
export function needsTags(items, folderTagsOn) {
  if (!folderTagsOn) return [];
  return items.filter((it) => HELD.includes(it.state) && it.imageId && it.folderClass !== undefined && !it.tagged);
}

/** The images of `batch` a folder tag goes to, one item per image id. */
export function folderTagTargets(batch) {
  const byId = new Map();
  for (const it of batch) {
    if (HELD.includes(it.state) && it.imageId && it.folderClass !== undefined && !byId.has(it.imageId)) byId.set(it.imageId, it);
  }
  return byId;
}

/** {matched, folders, allInClassFolders}: files in a folder named after a class, and whether every file in a folder is. */
export function folderTagFacts(items) {
  const matched = items.filter((it) => it.folderClass !== undefined);
  const inFolders = items.filter((it) => it.inFolder && it.state !== "skipped");
  return {
    matched: matched.length,
    folders: new Set(matched.map((it) => it.folderClass)).size,
    allInClassFolders: matched.length > 0 && matched.length >= inFolders.length,
  };
}

/**
 * The progress of `items`: {fraction, percent, total (bytes), sent, sendable (files),
 * summary, canStart, canRetry, done (all sent and tagged: on to the gallery)}. `running`: whether files are sending; `untagged`: how
 * many sent files still wait for their folder tag.
 */
export function uploadProgress(items, { running, untagged }) {
  const sendable = items.filter((it) => it.state !== "skipped");
  const total = sendable.reduce((s, it) => s + it.file.size, 0) || 1;
  const loaded = sendable.reduce((s, it) => s + (ANSWERED.includes(it.state) ? it.file.size : it.loaded), 0);
  const counts = {};
  for (const it of items) counts[it.state] = (counts[it.state] || 0) + 1;
  const tagged = items.filter((it) => it.tagged === "now").length;
  const unmappable = items.filter((it) => it.state === "stored" && it.unmappable).length;
  const waiting = items.some((it) => it.state === "waiting");
  const finished = items.length && !running && !items.some((it) => ["waiting", "uploading"].includes(it.state));
  return {
    fraction: loaded / total,
    percent: Math.round((loaded / total) * 100),
    total,
    sent: sendable.filter((it) => [...ANSWERED, "failed"].includes(it.state)).length,
    sendable: sendable.length,
    summary: items.length
      ? [...Object.entries(counts).map(([k, v]) => `${v} ${k}`), ...(tagged ? [`${tagged} tagged`] : []),
        ...(unmappable ? [`${unmappable} cannot be mapped (too small for the grid; see why below)`] : [])].join(" · ")
      : "",
    canStart: !running && (waiting || untagged > 0),
    canRetry: !running && items.some((it) => it.state === "failed"),
    done: Boolean(finished && items.some((it) => HELD.includes(it.state)) && !untagged),
  };
}

/** {stored, failed, duplicate, rejected, tagged, unmappable} of a finished upload (files sent by an earlier try not counted as stored). */
export function uploadOutcome(items) {
  const count = (test) => items.filter(test).length;
  return {
    stored: count((it) => it.state === "stored" && !it.earlier),
    failed: count((it) => it.state === "failed"),
    duplicate: count((it) => it.state === "duplicate"),
    rejected: count((it) => it.state === "rejected"),
    tagged: count((it) => it.tagged === "now"),
    unmappable: count((it) => it.state === "stored" && it.unmappable && !it.earlier),
  };
}

/**
 * The CSV's line after a batch: rows matched by any batch so far, and the problems of
 * rows no batch matched (a missing image may still come while files are sending).
 */
export function csvProgressText({ name, matched, problems, rows, sendingMore }) {
  const open = [...problems.values()].filter((p) => !matched.has(p.line) && !(p.problem === "no image with this filename" && sendingMore));
  const listed = open.length ? `; ${open.length} problem(s): ${open.slice(0, 3).map((p) => `line ${p.line}: ${p.problem}`).join("; ")}` : "";
  const soFar = sendingMore ? " so far" : "";
  return `${name ?? "CSV"}: ${matched.size} of ${plural(rows, "row")} matched${soFar}${listed}`;
}
