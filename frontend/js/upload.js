// Upload: files or whole folders by drag and drop or picker, an optional metadata CSV,
// per-file and overall progress, each file's outcome, and retry of failed batches only.
// The batch is remembered in the browser (what was sent, what was not), so a closed tab
// or a crash leaves an offer to finish it, and closing the tab while files send asks
// first. Moving to another screen does not stop it: the upload goes on in the
// background, its progress in the strip at the foot of every screen, and coming back
// shows the same screen with each file's outcome.
//
// The decisions without DOM are in upload-state.js, the elements in upload-view.js.

import { api, uploadBatch, ApiError } from "./api.js";
import { h, clear, toast, fmtBytes } from "./ui.js";
import { checkMetadataCsv, isMetadataCsv } from "./metadata-csv.js";
import * as saved from "./upload-memory.js";
import { showUploadProgress, showUploadFinished, hideUpload } from "./upload-strip.js";
import { announceImagesChanged } from "./data.js";
import { pointImportCard } from "./point-import.js";
import { readNextStep } from "./next-step-view.js";
import { uiConfig } from "./uiconfig.js";
import * as us from "./upload-state.js";
import { unmappableText } from "./unmappable.js";
import { buildPickers, buildFileList, addFileRow, showItemState, showResumeOffer } from "./upload-view.js";
import { plural } from "./words.js";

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
  const upload = new UploadScreen(root, project);
  return upload.leave;
}

class UploadScreen {
  constructor(root, project) {
    this.project = project;
    this.items = []; // {file, path, state, reason, loaded, row, bar, badge, why}
    this.metadata = null;
    this.csvMatched = new Set();
    this.csvProblems = new Map();
    this.running = false;
    this.folderTagTouched = false;
    this.abort = new AbortController();
    this.classByName = new Map(project.classList.map((c) => [c.name.toLowerCase(), c.index]));
    this.screen = h("div", { class: "upload-screen" });
    // Closing or reloading the tab while files are sending asks first.
    this.beforeUnload = (e) => {
      if (!this.running) return;
      e.preventDefault();
      e.returnValue = "";
    };
    window.addEventListener("beforeunload", this.beforeUnload);
    this.remembered = saved.load(project.id);
    this.leave = () => this.leaveScreen();
    this.build(root);
  }

  build(root) {
    const { project } = this;
    const pickers = buildPickers(this);
    uiConfig()
      .then((config) => { pickers.csvColumns.textContent = config.metadata_columns.join(", "); })
      .catch(() => { pickers.csvColumns.textContent = "filename (the server did not list the others; reload to try again)"; });
    const files = buildFileList(this, project);
    const resume = h("section", { class: "card resume-box", id: "resume-upload", role: "region", "aria-labelledby": "resume-title", hidden: true });
    this.ui = { ...pickers, ...files, resume };
    this.showResume();
    root.append(this.screen);
    this.screen.append(
      h("div", { class: "page-head" },
        h("div", { class: "grow" },
          h("h1", {}, "Upload"),
          h("p", {}, `Add photos to ${project.name}. A folder with one subfolder per class arrives tagged with those classes; the models learn from the tags.`)),
      ),
      resume,
      h("div", { class: "grid-2 upload-grid" }, pickers.drop, pickers.csvCard),
      files.card,
      pointImportCard(project),
    );
  }

  showResume() {
    showResumeOffer(this, this.ui.resume, this.remembered, this.remembered && saved.counts(this.remembered));
  }

  forgetRemembered() {
    saved.forget(this.project.id);
    this.remembered = null;
    this.showResume();
  }

  clearList() {
    if (this.running) return;
    this.items.length = 0;
    clear(this.ui.listEl);
    this.refresh();
  }

  // ---------- choosing files and the CSV

  async setMetadata(file) {
    const { ui } = this;
    this.metadata = file;
    this.csvMatched.clear();
    this.csvProblems.clear();
    ui.csvLabel.textContent = `${file.name} (${fmtBytes(file.size)})`;
    ui.csvLabel.classList.remove("muted");
    await this.showCsvCheck();
  }

  // The CSV is checked in the browser when picked: columns found, rows matched against
  // the chosen files, before anything is sent.
  async showCsvCheck() {
    if (!this.metadata) return;
    const names = this.items.filter((it) => it.state !== "skipped").map((it) => it.path.split("/").pop());
    const config = await uiConfig().catch(() => null);
    const check = config
      ? await checkMetadataCsv(this.metadata, names, config.metadata_columns)
      : { ok: true, message: "The server did not say which columns it reads, so the CSV was not checked here; it is still sent with the photos." };
    const { csvCheck } = this.ui;
    csvCheck.hidden = false;
    csvCheck.className = `small ${check.ok ? "" : "bad-text"}`;
    csvCheck.textContent = check.message;
  }

  addFiles(found) {
    const { items, remembered, ui } = this;
    if (this.running) {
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
      const before = remembered && saved.find(remembered, path, file.size);
      const it = us.newItem(file, path, { classByName: this.classByName, before });
      addFileRow(it, ui.listEl);
      items.push(it);
      if (it.earlier) showItemState(it, it.state, it.reason);
    }
    if (remembered?.folderTags && items.some((it) => it.earlier)) {
      ui.folderTag.checked = true;
      this.folderTagTouched = true;
    }
    this.refresh();
    // Only a CSV with a filename column is taken as metadata by itself (a survey folder
    // may hold other tables, such as cells.csv).
    if (!this.metadata && csvs.length) this.pickCsv(csvs);
    else if (this.metadata) this.showCsvCheck();
  }

  async pickCsv(csvs) {
    for (const file of csvs) {
      if (await isMetadataCsv(file)) {
        await this.setMetadata(file);
        return;
      }
    }
    const { csvCheck } = this.ui;
    csvCheck.hidden = false;
    csvCheck.className = "small muted";
    csvCheck.textContent = `Not taken as metadata (no filename column): ${csvs.map((f) => f.name).join(", ")}.`;
  }

  // ---------- what the screen shows

  refreshFolderTags() {
    const { ui } = this;
    const facts = us.folderTagFacts(this.items);
    ui.folderTagRow.hidden = !facts.matched;
    // On by default when every folder holding images is named after a class.
    if (!this.folderTagTouched && !this.running) ui.folderTag.checked = facts.allInClassFolders;
    ui.folderTagText.textContent = `Tag each image with its folder's class (${plural(facts.matched, "image")} in ${plural(facts.folders, "class folder")})`;
  }

  refresh() {
    const { ui, items, project, running } = this;
    this.refreshFolderTags();
    const p = us.uploadProgress(items, { running, untagged: this.needsTags().length });
    ui.overallBar.set(p.fraction);
    ui.overallText.textContent = items.length ? `${p.percent}% of ${fmtBytes(p.total)}` : "No files yet";
    ui.summary.textContent = p.summary;
    ui.retryBtn.hidden = !p.canRetry;
    ui.clearBtn.disabled = running || !items.length;
    ui.nextLink.hidden = !p.done;
    if (!p.done) ui.nextText.hidden = true;
    ui.startBtn.hidden = !ui.nextLink.hidden;
    ui.startBtn.disabled = !p.canStart;
    if (running && background.has(project.id)) {
      showUploadProgress(project.id, project.name, `Uploading to ${project.name}: ${p.sent} of ${plural(p.sendable, "file")}, ${p.percent}%`, p.fraction);
    }
  }

  needsTags() {
    return us.needsTags(this.items, this.ui.folderTag.checked);
  }

  remember() {
    const { items } = this;
    saved.save(this.project.id, { startedAt: this.remembered?.startedAt ?? Date.now(), folder: items.some((it) => it.inFolder), folderTags: this.ui.folderTag.checked, items });
  }

  // ---------- sending

  async start(retry) {
    const { items, project } = this;
    if (this.running) return;
    const todo = items.filter((it) => it.state === "waiting" || (retry && it.state === "failed"));
    if (!todo.length && !this.needsTags().length) return;
    this.running = true;
    this.remembered = this.remembered ?? { startedAt: Date.now() };
    this.remember();
    this.ui.resume.hidden = true;
    for (const it of todo) {
      it.loaded = 0;
      it.bar.set(0, "");
      showItemState(it, "waiting");
    }
    this.refresh();
    const queue = us.batches(todo, { maxFiles: batchFiles(), maxBytes: BATCH_BYTES });
    const lane = async () => {
      for (const batch of queue) {
        if (this.abort.signal.aborted) break;
        await this.sendBatch(batch);
        this.refresh();
      }
    };
    await Promise.all(Array.from({ length: UPLOADS_IN_FLIGHT }, lane));
    // Images sent by an earlier, interrupted try that never got their folder tag.
    const untagged = this.needsTags();
    await this.applyFolderTags(untagged);
    announceImagesChanged(project.id, us.sentIds(untagged.filter((it) => it.tagged)));
    await this.showNextStep();
    this.running = false;
    this.refresh();
    this.reportFinished();
  }

  /** Point the finished upload's link at what the project needs now (its counts say). */
  async showNextStep() {
    const { ui } = this;
    const read = await readNextStep(this.project);
    ui.nextText.hidden = !read;
    if (!read) return;
    ui.nextText.textContent = read.next.text;
    ui.nextLink.textContent = `${read.next.action} →`;
    ui.nextLink.href = read.next.href;
    ui.nextLink.dataset.step = read.next.key;
  }

  /** Say how the upload ended: in the strip when the screen was left, and as a toast. */
  reportFinished() {
    const { project, screen } = this;
    const { stored, failed, duplicate, rejected, tagged, unmappable } = us.uploadOutcome(this.items);
    const taggedText = (tagged ? `, ${tagged} tagged with their folder's class` : "") +
      (unmappable ? `; ${unmappableText(unmappable)} (the list says why)` : "");
    if (background.has(project.id)) {
      const text = failed
        ? `Upload to ${project.name}: ${failed} file(s) did not reach the server`
        : `Upload to ${project.name} finished: ${stored} stored${taggedText}`;
      showUploadFinished(project.id, project.name, text, { failed: failed > 0, onGone: () => {
        if (background.get(project.id)?.screen === screen) background.delete(project.id);
        this.dispose();
      } });
    }
    if (failed) {
      this.remember();
      // Sticky: it may be read on another screen, long after the upload ended.
      toast(`${failed} file(s) did not reach the server; press "Retry failed" on the upload screen.`, "bad", { sticky: true });
    } else {
      saved.forget(project.id);
      this.remembered = null;
      // Nothing new stored is not a success to celebrate: say what happened instead.
      if (stored) toast(`Upload finished: ${stored} stored${taggedText}.`, unmappable ? "warn" : "ok");
      else toast(`Upload finished: nothing new stored (${duplicate} already in the project, ${rejected} rejected)${taggedText}.`, tagged ? "" : "warn");
    }
  }

  async sendBatch(batch) {
    const form = new FormData();
    for (const it of batch) {
      showItemState(it, "uploading");
      // The whole relative path: the server keeps the folder beside the file name.
      form.append("files", it.file, it.path);
    }
    if (this.metadata) form.append("metadata", this.metadata, this.metadata.name);
    this.refresh();
    const sizes = batch.map((it) => it.file.size);
    try {
      const res = await uploadBatch(`/projects/${this.project.id}/images`, form, (loaded) => {
        const parts = us.spreadLoaded(loaded, sizes);
        batch.forEach((it, i) => {
          it.loaded = parts[i];
          if (it.state === "uploading") it.bar.set((it.loaded / (sizes[i] || 1)) * 0.97);
        });
        this.refresh();
      }, this.abort.signal);
      this.applyOutcomes(batch, res);
      this.remember();
      await this.applyFolderTags(batch.filter((it) => !it.tagged));
      this.remember();
      announceImagesChanged(this.project.id, us.sentIds(batch));
    } catch (err) {
      const reason = err instanceof ApiError && err.status ? `server answered ${err.status}: ${err.message}` : err.message;
      for (const it of batch) {
        it.loaded = 0;
        showItemState(it, "failed", reason);
      }
    }
  }

  // Folder tags go to images without a tag only: a duplicate keeps a tag someone set.
  async applyFolderTags(batch) {
    if (!this.ui.folderTag.checked) return;
    const byId = us.folderTagTargets(batch);
    if (!byId.size) return;
    try {
      const res = await api.post(`/projects/${this.project.id}/image-labels`, {
        only_unlabelled: true,
        items: [...byId.values()].map((it) => ({ image_id: it.imageId, label: it.folderClass })),
      });
      const changed = new Set(res.updated_ids || []);
      for (const it of byId.values()) {
        const name = this.project.classList[it.folderClass].name;
        it.tagged = changed.has(it.imageId) ? "now" : "before";
        const head = it.state === "duplicate" || it.unmappable ? `${it.reason}; ` : "";
        it.why.textContent = changed.has(it.imageId) ? `${head}tagged ${name}` : `${head}already tagged`;
      }
    } catch (err) {
      toast(`Folder tags not saved: ${err.message}`, "bad", { sticky: true });
    }
  }

  sendingMore() {
    return this.items.some((it) => it.state === "waiting" || it.state === "uploading");
  }

  applyOutcomes(batch, res) {
    const results = Array.isArray(res) ? res : res?.files ?? [];
    batch.forEach((it, i) => {
      const outcome = us.outcomeOf(us.outcomeAt(results, i));
      if ("imageId" in outcome) it.imageId = outcome.imageId;
      it.unmappable = Boolean(outcome.unmappable);
      showItemState(it, outcome.state, outcome.reason);
      it.row.classList.toggle("unmappable", it.unmappable);
    });
    const meta = res?.metadata;
    if (meta) {
      // The CSV goes with every batch: a row counts as matched once any batch matched it,
      // and a row's problem stands only while no batch has matched it.
      for (const line of meta.matched_lines || []) this.csvMatched.add(line);
      for (const p of meta.problems || []) this.csvProblems.set(`${p.line}:${p.problem}`, p);
      this.ui.csvLabel.textContent = us.csvProgressText({
        name: this.metadata?.name, matched: this.csvMatched, problems: this.csvProblems, rows: meta.rows, sendingMore: this.sendingMore(),
      });
    }
  }

  dispose() {
    window.removeEventListener("beforeunload", this.beforeUnload);
    this.abort.abort();
  }

  // Leaving the screen while files send keeps the upload going (the router's cleanup).
  leaveScreen() {
    if (!this.running) {
      this.dispose();
      return;
    }
    background.set(this.project.id, { screen: this.screen, leave: this.leave });
    this.refresh();
  }
}
