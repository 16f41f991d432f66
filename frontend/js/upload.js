// Upload: files or whole folders by drag and drop or picker, an optional metadata CSV,
// per-file and overall progress, each file's outcome, and retry of failed batches only.
// The batch is remembered in the browser (what was sent, what was not), so a closed tab
// or a crash leaves an offer to finish it, and closing the tab while files send asks
// first. Moving to another screen does not stop it: the upload goes on in the
// background, its progress in the strip at the foot of every screen, and coming back
// shows the same screen with each file's outcome.

import { api, uploadBatch, ApiError } from "./api.js";
import { h, clear, toast, fmtBytes, progressBar, stateBadge } from "./ui.js";
import { checkMetadataCsv, isMetadataCsv } from "./metadata-csv.js";
import * as saved from "./upload-memory.js";
import { showUploadProgress, showUploadFinished, hideUpload } from "./upload-strip.js";
import { announceImagesChanged } from "./data.js";
import { pointImportCard } from "./point-import.js";

const IMAGE_EXT = /\.(jpe?g|png|tiff?|webp|bmp|gif|heic)$/i;
// Tests may lower the batch size (window.__seagrassUploadBatchFiles) to exercise retries.
const batchFiles = () => window.__seagrassUploadBatchFiles || 16;
const BATCH_BYTES = 24 * 1024 * 1024;
// Batches sent at once: the next one streams in while the server stores and syncs the
// last files of the one before (one at a time left it idle for that; bench/api.py
// measures both). Kept in step with bench/api.py's WEB_UI_IN_FLIGHT.
const UPLOADS_IN_FLIGHT = 2;
// Upload screens left while their files were still sending, by project id: the screen
// (detached, still running) and the cleanup that lets it go.
const background = new Map();

export async function render(root, ctx) {
  const project = ctx.project;
  const kept = background.get(project.id);
  if (kept) {
    // Back on the screen of an upload that went on without it: the same screen again.
    background.delete(project.id);
    hideUpload(project.id);
    root.append(kept.screen);
    return kept.leave;
  }
  const items = []; // {file, path, state, reason, loaded, row, bar, badge, why}
  let metadata = null;
  const csvMatched = new Set();
  const csvProblems = new Map();
  let running = false;
  let folderTagTouched = false;
  const abort = new AbortController();
  const screen = h("div", { class: "upload-screen" });
  // Closing or reloading the tab while files are sending asks first.
  const beforeUnload = (e) => {
    if (!running) return;
    e.preventDefault();
    e.returnValue = "";
  };
  window.addEventListener("beforeunload", beforeUnload);
  let remembered = saved.load(project.id);

  const listEl = h("div", { class: "upload-list", role: "list", "aria-label": "Files to upload" });
  const overallBar = progressBar(0, { big: true, label: "Overall upload progress" });
  const overallText = h("span", { class: "num small", id: "overall-text" }, "No files yet");
  const summary = h("p", { class: "small", id: "upload-summary", "aria-live": "polite" });
  const startBtn = h("button", { class: "btn primary", type: "button", id: "start-upload", disabled: true, onclick: () => start(false) }, "Upload");
  const retryBtn = h("button", { class: "btn", type: "button", id: "retry-failed", hidden: true, onclick: () => start(true) }, "Retry failed");
  const nextLink = h("a", { class: "btn primary", href: `#/p/${project.id}/gallery`, id: "to-gallery", hidden: true }, "Tag them in the gallery →");
  const clearBtn = h("button", { class: "btn ghost", type: "button", disabled: true, onclick: () => {
    if (running) return;
    items.length = 0;
    clear(listEl);
    refresh();
  } }, "Clear list");

  const fileInput = h("input", { type: "file", multiple: true, accept: "image/*", id: "file-input", class: "sr-only", tabindex: "-1", "aria-label": "Survey photos",
    onchange: (e) => { addFiles([...e.target.files].map((f) => ({ file: f, path: f.name }))); e.target.value = ""; } });
  const dirInput = h("input", { type: "file", multiple: true, webkitdirectory: "", id: "dir-input", class: "sr-only", tabindex: "-1", "aria-label": "A folder of survey photos",
    onchange: (e) => { addFiles([...e.target.files].map((f) => ({ file: f, path: f.webkitRelativePath || f.name }))); e.target.value = ""; } });
  const csvInput = h("input", { type: "file", accept: ".csv,text/csv", id: "csv-input", class: "sr-only", tabindex: "-1", "aria-label": "Metadata CSV",
    onchange: (e) => { if (e.target.files[0]) setMetadata(e.target.files[0]); e.target.value = ""; } });
  const csvLabel = h("span", { class: "small muted", id: "csv-name" }, "None: site, depth and GPS can be added later.");
  const csvCheck = h("p", { class: "small", id: "csv-check", "aria-live": "polite", hidden: true });
  // DeepSeagrass-style folders (ROOT/<Class>/*.jpg): offer the folder name as the tag.
  const folderTag = h("input", { type: "checkbox", id: "folder-tags", onchange: () => { folderTagTouched = true; } });
  const folderTagText = h("span", {}, "");
  const folderTagRow = h("label", { class: "inline-field small", for: "folder-tags", hidden: true, style: { marginTop: "10px" } }, folderTag, folderTagText);
  const classByName = new Map(project.classList.map((c) => [c.name.toLowerCase(), c.index]));

  const drop = h("div", { class: "dropzone", id: "dropzone" },
    h("div", { class: "big" }, "Drop survey photos or a whole folder here"),
    h("p", { class: "muted" }, "JPEG, PNG or TIFF. Files are checked on the server: duplicates are recognised by content."),
    h("div", { class: "row", style: { justifyContent: "center", marginTop: "12px" } },
      h("button", { class: "btn", type: "button", onclick: () => fileInput.click() }, "Choose files…"),
      h("button", { class: "btn", type: "button", onclick: () => dirInput.click() }, "Choose folder…"),
    ),
    fileInput, dirInput,
  );
  drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", async (e) => {
    e.preventDefault();
    drop.classList.remove("over");
    const found = await filesFromDrop(e.dataTransfer);
    addFiles(found);
  });

  const resume = h("section", { class: "card resume-box", id: "resume-upload", role: "region", "aria-labelledby": "resume-title", hidden: true });
  function showResume() {
    clear(resume);
    resume.hidden = !remembered;
    if (!remembered) return;
    const c = saved.counts(remembered);
    resume.append(
      h("h2", { id: "resume-title" }, "An upload did not finish"),
      h("p", { id: "resume-text" }, `Started ${new Date(remembered.startedAt).toLocaleString()}: ${c.sent} of ${c.total} files reached the server, ${c.unsent} did not${c.untagged ? `, ${c.untagged} still need their folder tag` : ""}. `,
        "Choose the same folder (or files) again to finish it: what was sent is not sent twice."),
      h("div", { class: "row" },
        h("button", { class: "btn primary", type: "button", id: "resume-choose", onclick: () => (remembered.folder ? dirInput : fileInput).click() }, remembered.folder ? "Choose the folder again…" : "Choose the files again…"),
        h("button", { class: "btn ghost", type: "button", id: "resume-forget", onclick: () => { saved.forget(project.id); remembered = null; showResume(); } }, "Forget it")));
  }
  showResume();

  root.append(screen);
  screen.append(
    h("div", { class: "page-head" },
      h("div", { class: "grow" },
        h("h1", {}, "Upload"),
        h("p", {}, `Add photos to ${project.name}. Tag them in the gallery afterwards; the models learn from those tags.`)),
    ),
    resume,
    h("div", { class: "grid-2 upload-grid" },
      drop,
      h("section", { class: "card", "aria-labelledby": "csv-title" },
        h("h2", { id: "csv-title" }, "Metadata CSV (optional)"),
        h("p", { class: "muted small" }, "Columns: ", h("code", {}, "filename, site, latitude, longitude, depth, taken_at"), ". Rows are matched by file name."),
        h("div", { class: "row" },
          h("button", { class: "btn small", type: "button", onclick: () => csvInput.click() }, "Choose CSV…"),
          csvInput, csvLabel),
        csvCheck,
        folderTagRow,
      ),
    ),
    h("section", { class: "card", style: { marginTop: "16px" }, "aria-labelledby": "queue-title" },
      h("div", { class: "row", style: { marginBottom: "12px" } },
        h("h2", { id: "queue-title", style: { margin: 0 } }, "Files"), h("span", { class: "spacer" }), clearBtn, retryBtn, startBtn, nextLink),
      h("div", { class: "overall", style: { marginBottom: "12px" } }, overallBar, overallText),
      summary,
      listEl,
    ),
    pointImportCard(project),
  );

  async function setMetadata(file) {
    metadata = file;
    csvMatched.clear();
    csvProblems.clear();
    csvLabel.textContent = `${file.name} (${fmtBytes(file.size)})`;
    csvLabel.classList.remove("muted");
    await showCsvCheck();
  }

  // The CSV is checked in the browser when picked: columns found, rows matched against
  // the chosen files, before anything is sent.
  async function showCsvCheck() {
    if (!metadata) return;
    const names = items.filter((it) => it.state !== "skipped").map((it) => it.path.split("/").pop());
    const check = await checkMetadataCsv(metadata, names);
    csvCheck.hidden = false;
    csvCheck.className = `small ${check.ok ? "" : "bad-text"}`;
    csvCheck.textContent = check.message;
  }

  function addFiles(found) {
    if (running) {
      toast("Wait for the current upload to finish.", "bad");
      return;
    }
    const seen = new Set(items.map((it) => `${it.path}:${it.file.size}`));
    const csvs = [];
    for (const { file, path } of found) {
      const base = path.split("/").pop();
      if (base.startsWith(".")) continue;
      if (/\.csv$/i.test(base)) {
        csvs.push(file);
        continue;
      }
      const key = `${path}:${file.size}`;
      if (seen.has(key)) continue;
      seen.add(key);
      const parts = path.split("/");
      const folderClass = parts.length > 1 ? classByName.get(parts[parts.length - 2].toLowerCase()) : undefined;
      const it = { file, path, state: "waiting", reason: "", loaded: 0, folderClass, inFolder: parts.length > 1 };
      const before = remembered && saved.find(remembered, path, file.size);
      if (!IMAGE_EXT.test(base)) {
        it.state = "skipped";
        it.reason = "not an image file type; not sent";
      } else if (before && ["stored", "duplicate", "rejected"].includes(before.state)) {
        // Sent by the unfinished upload: not sent again; still tagged below if needed.
        it.state = before.state;
        it.imageId = before.imageId;
        it.tagged = before.tagged ? "before" : null;
        it.earlier = true;
        it.reason = before.state === "rejected" ? before.reason : "sent earlier";
      }
      it.bar = progressBar(0, { label: `Upload progress of ${path}` });
      it.badge = h("span", {}, stateBadge(it.state));
      it.why = h("span", { class: "why" }, it.reason);
      it.row = h("div", { class: "upload-item", role: "listitem", "data-file": base },
        h("span", { class: "name", title: path }, path), h("span", { class: "muted small num" }, fmtBytes(file.size)), it.bar,
        h("span", { class: "row", style: { gap: "8px", flexWrap: "nowrap" } }, it.badge, it.why));
      items.push(it);
      listEl.append(it.row);
      if (it.earlier) setState(it, it.state, it.reason);
    }
    if (remembered?.folderTags && items.some((it) => it.earlier)) {
      folderTag.checked = true;
      folderTagTouched = true;
    }
    refresh();
    // Only a CSV with a filename column is taken as metadata by itself (a survey folder
    // may hold other tables, such as cells.csv).
    if (!metadata && csvs.length) pickCsv(csvs);
    else if (metadata) showCsvCheck();
  }

  async function pickCsv(csvs) {
    for (const file of csvs) {
      if (await isMetadataCsv(file)) {
        await setMetadata(file);
        return;
      }
    }
    csvCheck.hidden = false;
    csvCheck.className = "small muted";
    csvCheck.textContent = `Not taken as metadata (no filename column): ${csvs.map((f) => f.name).join(", ")}.`;
  }

  function setState(it, state, reason = "") {
    it.state = state;
    it.reason = reason;
    it.row.className = `upload-item ${state}`;
    clear(it.badge).append(stateBadge(state));
    it.why.textContent = reason;
    if (state === "stored" || state === "duplicate") it.bar.set(1, "ok");
    else if (state === "rejected" || state === "failed") it.bar.set(1, "bad");
  }

  function refreshFolderTags() {
    const matched = items.filter((it) => it.folderClass !== undefined);
    folderTagRow.hidden = !matched.length;
    const folders = new Set(matched.map((it) => it.folderClass));
    // On by default when every folder holding images is named after a class.
    const inFolders = items.filter((it) => it.inFolder && it.state !== "skipped");
    if (!folderTagTouched && !running) folderTag.checked = matched.length > 0 && matched.length >= inFolders.length;
    folderTagText.textContent = `Tag each image with its folder's class (${matched.length} images in ${folders.size} class folder${folders.size === 1 ? "" : "s"})`;
  }

  function refresh() {
    refreshFolderTags();
    const sendable = items.filter((it) => it.state !== "skipped");
    const total = sendable.reduce((s, it) => s + it.file.size, 0) || 1;
    const loaded = sendable.reduce((s, it) => s + (["stored", "duplicate", "rejected"].includes(it.state) ? it.file.size : it.loaded), 0);
    overallBar.set(loaded / total);
    const counts = {};
    for (const it of items) counts[it.state] = (counts[it.state] || 0) + 1;
    overallText.textContent = items.length ? `${Math.round((loaded / total) * 100)}% of ${fmtBytes(total)}` : "No files yet";
    const tagged = items.filter((it) => it.tagged === "now").length;
    summary.textContent = items.length
      ? [...Object.entries(counts).map(([k, v]) => `${v} ${k}`), ...(tagged ? [`${tagged} tagged`] : [])].join(" · ")
      : "";
    startBtn.disabled = running || !items.some((it) => it.state === "waiting");
    retryBtn.hidden = running || !items.some((it) => it.state === "failed");
    clearBtn.disabled = running || !items.length;
    const finished = items.length && !running && !items.some((it) => ["waiting", "uploading"].includes(it.state));
    nextLink.hidden = !(finished && items.some((it) => it.state === "stored" || it.state === "duplicate") && !needsTags().length);
    startBtn.hidden = !nextLink.hidden;
    startBtn.disabled = running || !(items.some((it) => it.state === "waiting") || needsTags().length);
    if (running && background.has(project.id)) {
      const sent = sendable.filter((it) => ["stored", "duplicate", "rejected", "failed"].includes(it.state)).length;
      showUploadProgress(project.id, project.name, `Uploading to ${project.name}: ${sent} of ${sendable.length} files, ${Math.round((loaded / total) * 100)}%`, loaded / total);
    }
  }

  /** Sent images (this time or by an earlier try) still missing their folder tag. */
  // The ids of the files in `list` that the project now holds (new or already there).
  function sentIds(list) {
    return list.filter((it) => ["stored", "duplicate"].includes(it.state) && it.imageId).map((it) => it.imageId);
  }

  function needsTags() {
    if (!folderTag.checked) return [];
    return items.filter((it) => ["stored", "duplicate"].includes(it.state) && it.imageId && it.folderClass !== undefined && !it.tagged);
  }

  function remember() {
    saved.save(project.id, { startedAt: remembered?.startedAt ?? Date.now(), folder: items.some((it) => it.inFolder), folderTags: folderTag.checked, items });
  }

  async function start(retry) {
    if (running) return;
    const todo = items.filter((it) => it.state === "waiting" || (retry && it.state === "failed"));
    if (!todo.length && !needsTags().length) return;
    running = true;
    remembered = remembered ?? { startedAt: Date.now() };
    remember();
    resume.hidden = true;
    for (const it of todo) {
      it.loaded = 0;
      it.bar.set(0, "");
      setState(it, "waiting");
    }
    refresh();
    const queue = batches(todo);
    const lane = async () => {
      for (const batch of queue) {
        if (abort.signal.aborted) break;
        await sendBatch(batch);
        refresh();
      }
    };
    await Promise.all(Array.from({ length: UPLOADS_IN_FLIGHT }, lane));
    // Images sent by an earlier, interrupted try that never got their folder tag.
    const untagged = needsTags();
    await applyFolderTags(untagged);
    announceImagesChanged(project.id, sentIds(untagged.filter((it) => it.tagged)));
    running = false;
    refresh();
    const stored = items.filter((it) => it.state === "stored" && !it.earlier).length;
    const failed = items.filter((it) => it.state === "failed").length;
    const tagged = items.filter((it) => it.tagged === "now").length;
    const taggedText = tagged ? `, ${tagged} tagged with their folder's class` : "";
    if (background.has(project.id)) {
      const text = failed
        ? `Upload to ${project.name}: ${failed} file(s) did not reach the server`
        : `Upload to ${project.name} finished: ${stored} stored${taggedText}`;
      showUploadFinished(project.id, project.name, text, { failed: failed > 0, onGone: () => {
        if (background.get(project.id)?.screen === screen) background.delete(project.id);
        dispose();
      } });
    }
    if (failed) {
      remember();
      // Sticky: it may be read on another screen, long after the upload ended.
      toast(`${failed} file(s) did not reach the server; press "Retry failed" on the upload screen.`, "bad", { sticky: true });
    } else {
      saved.forget(project.id);
      remembered = null;
      const dup = items.filter((it) => it.state === "duplicate").length;
      const rejected = items.filter((it) => it.state === "rejected").length;
      // Nothing new stored is not a success to celebrate: say what happened instead.
      if (stored) toast(`Upload finished: ${stored} stored${taggedText}.`, "ok");
      else toast(`Upload finished: nothing new stored (${dup} already in the project, ${rejected} rejected)${taggedText}.`, tagged ? "" : "warn");
    }
  }

  async function sendBatch(batch) {
    const form = new FormData();
    for (const it of batch) {
      setState(it, "uploading");
      // The whole relative path: the server keeps the folder beside the file name.
      form.append("files", it.file, it.path);
    }
    if (metadata) form.append("metadata", metadata, metadata.name);
    refresh();
    const sizes = batch.map((it) => it.file.size);
    try {
      const res = await uploadBatch(`/projects/${project.id}/images`, form, (loaded) => {
        // Multipart sends the files in order: spread the loaded bytes over them.
        let rest = loaded;
        batch.forEach((it, i) => {
          it.loaded = Math.max(0, Math.min(sizes[i], rest));
          rest -= sizes[i];
          if (it.state === "uploading") it.bar.set((it.loaded / (sizes[i] || 1)) * 0.97);
        });
        refresh();
      }, abort.signal);
      applyOutcomes(batch, res);
      remember();
      await applyFolderTags(batch.filter((it) => !it.tagged));
      remember();
      announceImagesChanged(project.id, sentIds(batch));
    } catch (err) {
      const reason = err instanceof ApiError && err.status ? `server answered ${err.status}: ${err.message}` : err.message;
      for (const it of batch) {
        it.loaded = 0;
        setState(it, "failed", reason);
      }
    }
  }

  // Folder tags go to images without a tag only: a duplicate keeps a tag someone set.
  async function applyFolderTags(batch) {
    if (!folderTag.checked) return;
    const byId = new Map();
    for (const it of batch) {
      if (["stored", "duplicate"].includes(it.state) && it.imageId && it.folderClass !== undefined && !byId.has(it.imageId)) byId.set(it.imageId, it);
    }
    if (!byId.size) return;
    try {
      const res = await api.post(`/projects/${project.id}/image-labels`, {
        only_unlabelled: true,
        items: [...byId.values()].map((it) => ({ image_id: it.imageId, label: it.folderClass })),
      });
      const changed = new Set(res.updated_ids || []);
      for (const it of byId.values()) {
        const name = project.classList[it.folderClass].name;
        it.tagged = changed.has(it.imageId) ? "now" : "before";
        const head = it.state === "duplicate" ? `${it.reason}; ` : "";
        it.why.textContent = changed.has(it.imageId) ? `${head}tagged ${name}` : `${head}already tagged`;
      }
    } catch (err) {
      toast(`Folder tags not saved: ${err.message}`, "bad", { sticky: true });
    }
  }

  const sendingMore = () => items.some((it) => it.state === "waiting" || it.state === "uploading");

  function applyOutcomes(batch, res) {
    const results = Array.isArray(res) ? res : res?.files ?? [];
    batch.forEach((it, i) => {
      // Outcomes carry the file's position in the request; fall back to list order.
      const r = results.find((x) => x.index === i) ?? results[i];
      if (!r) {
        setState(it, "failed", "the server gave no outcome for this file");
        return;
      }
      const status = String(r.status ?? "stored").toLowerCase();
      if (status === "duplicate") {
        it.imageId = r.image_id;
        setState(it, "duplicate", r.reason || "already in this project");
      }
      else if (status === "rejected") setState(it, "rejected", r.reason || "rejected");
      else {
        it.imageId = r.image_id;
        setState(it, "stored", "");
      }
    });
    const meta = res?.metadata;
    if (meta) {
      // The CSV goes with every batch: a row counts as matched once any batch matched it,
      // and a row's problem stands only while no batch has matched it.
      for (const line of meta.matched_lines || []) csvMatched.add(line);
      for (const p of meta.problems || []) csvProblems.set(`${p.line}:${p.problem}`, p);
      const open = [...csvProblems.values()].filter((p) => !csvMatched.has(p.line) && !(p.problem === "no image with this filename" && sendingMore()));
      const problems = open.length ? `; ${open.length} problem(s): ${open.slice(0, 3).map((p) => `line ${p.line}: ${p.problem}`).join("; ")}` : "";
      const soFar = sendingMore() ? " so far" : "";
      csvLabel.textContent = `${metadata?.name ?? "CSV"}: ${csvMatched.size} of ${meta.rows} rows matched${soFar}${problems}`;
    }
  }

  function dispose() {
    window.removeEventListener("beforeunload", beforeUnload);
    abort.abort();
  }

  // Leaving the screen while files send keeps the upload going (the router's cleanup).
  function leave() {
    if (!running) {
      dispose();
      return;
    }
    background.set(project.id, { screen, leave });
    refresh();
  }
  return leave;
}

function* batches(list) {
  let batch = [];
  let bytes = 0;
  for (const it of list) {
    if (batch.length && (batch.length >= batchFiles() || bytes + it.file.size > BATCH_BYTES)) {
      yield batch;
      batch = [];
      bytes = 0;
    }
    batch.push(it);
    bytes += it.file.size;
  }
  if (batch.length) yield batch;
}

/** Files from a drop, walking dropped folders (webkitGetAsEntry) recursively. */
async function filesFromDrop(dt) {
  const entries = [...(dt.items || [])].map((item) => item.webkitGetAsEntry?.()).filter(Boolean);
  if (!entries.length) return [...(dt.files || [])].map((f) => ({ file: f, path: f.name }));
  const out = [];
  const walk = async (entry, prefix) => {
    if (entry.isFile) {
      const file = await new Promise((res, rej) => entry.file(res, rej));
      out.push({ file, path: prefix + file.name });
    } else if (entry.isDirectory) {
      const reader = entry.createReader();
      for (;;) {
        const chunk = await new Promise((res, rej) => reader.readEntries(res, rej));
        if (!chunk.length) break;
        for (const child of chunk) await walk(child, `${prefix}${entry.name}/`);
      }
    }
  };
  for (const entry of entries) await walk(entry, "");
  return out;
}
