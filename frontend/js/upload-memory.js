// The upload batch remembered in the browser (localStorage), file by file: what reached
// the server (with its image id and whether its folder tag was applied) and what did
// not, so reopening the upload screen after a closed tab offers to finish the batch.

const KEY = (pid) => `seagrass.upload.${pid}`;
const SENT = new Set(["stored", "duplicate", "rejected"]);

export function load(pid) {
  try {
    const batch = JSON.parse(localStorage.getItem(KEY(pid)) || "null");
    if (batch && Array.isArray(batch.files) && batch.files.length) return batch;
  } catch {
    /* unreadable: nothing to resume */
  }
  return null;
}

/** Save the batch: {startedAt, folder, folderTags, items: [{path, file, state, ...}]}. */
export function save(pid, { startedAt, folder, folderTags, items }) {
  const files = items
    .filter((it) => it.state !== "skipped")
    .map((it) => ({
      path: it.path,
      size: it.file.size,
      // A file cut off mid-send did not arrive, as far as anyone can tell.
      state: SENT.has(it.state) ? it.state : "waiting",
      imageId: it.imageId ?? null,
      reason: it.state === "rejected" ? it.reason : "",
      tagged: it.tagged ?? null,
      folderClass: it.folderClass ?? null,
    }));
  try {
    localStorage.setItem(KEY(pid), JSON.stringify({ startedAt, folder, folderTags, files }));
  } catch {
    /* storage full: the batch cannot be resumed, the upload itself goes on */
  }
}

export function forget(pid) {
  localStorage.removeItem(KEY(pid));
}

export function find(batch, path, size) {
  return batch.files.find((f) => f.path === path && f.size === size) || null;
}

export function counts(batch) {
  const sent = batch.files.filter((f) => SENT.has(f.state)).length;
  const untagged = batch.folderTags
    ? batch.files.filter((f) => f.folderClass !== null && f.state !== "rejected" && !f.tagged).length
    : 0;
  return { total: batch.files.length, sent, unsent: batch.files.length - sent, untagged };
}
