// The review screen of one image, once its reads are in: the layout, the grid overlay
// and zoom, painting and the review tools, saving (with the merge on a 409), staleness
// across tabs, the keys, and next/previous along the review order.

import { api, ApiError } from "./api.js";
import { h, clear, toast, fmtPct, dialog, isTyping } from "./ui.js";
import { GridOverlay, UNCLASSIFIED, mark } from "./grid-overlay.js";
import { ZoomView } from "./zoom.js";
import { nearChance, noveltyWarning, imageUrl, neighbours, kindTitle, reviewQueue } from "./data.js";
import { navigate } from "./state.js";
import * as edits from "./review-edits.js";
import * as rs from "./review-state.js";
import { buildStage, buildToolbar, buildShowCard, buildPaintCard, buildAcceptCard, buildLegendCard, buildScoringNote, showHoverCard } from "./review-layout.js";
import { askMerge } from "./review-merge.js";
import { plural } from "./words.js";
import { saveOnLeave } from "./review-leave.js";
import { announceRetrain, retrainLineEl } from "./retrain-notice.js";
import { retrainLine } from "./retrain-words.js";

/**
 * `cells` (review-edits.js) holds the labels and their history, `state` the screen's
 * other choices (source shown, paint class, threshold, saving, staleness), `ui` the
 * elements review-layout.js built. Every edit goes through `cells`; its `onCell` repaints.
 */
export class ReviewScreen {
  constructor(root, { project, me, imageId, detail, layers, kinds, photo }) {
    this.project = project;
    this.classes = project.classList;
    this.me = me;
    this.imageId = imageId;
    this.detail = detail;
    this.layers = layers;
    this.kinds = kinds;
    this.sources = rs.labelSources(kinds, layers);
    this.rows = detail.grid_rows ?? project.rows;
    this.cols = detail.grid_cols ?? project.cols;
    this.n = this.rows * this.cols;
    this.cells = new edits.CellEdits({
      n: this.n, cols: this.cols, cells: detail.cells, version: detail.labels_version ?? 0, onCell: (i) => this.cellChanged(i),
    });
    this.state = { source: rs.defaultSource(kinds, layers), current: 0, saving: false, threshold: 0.8, stale: null, latest: null, acceptedFrom: null };
    // Painting defaults to the image's own tag: usually the class the reviewer wants.
    if (detail.label !== null && detail.label !== undefined) this.state.current = detail.label;
    this.lastHover = null;
    this.nb = null;
    this.build(root, photo);
    this.mountOverlay();
    this.firstPaint(photo);
  }

  build(root, photo) {
    const { classes, detail, state, layers, sources, rows, cols } = this;
    const stage = buildStage(this, { photo, rows, cols, classes });
    const toolbar = buildToolbar(this, { detail, classes });
    const show = buildShowCard(this, { sources, layers, source: state.source });
    const paint = buildPaintCard(this, { classes, current: state.current, unclassified: this.project.unclassified_cells });
    const accept = buildAcceptCard(this, state.threshold);
    const side = h("aside", { class: "review-side", "aria-label": "Review tools" },
      show.card, paint.card, accept.card, buildLegendCard(classes));
    this.ui = { ...stage, ...toolbar, ...show, ...paint, ...accept, side, paintCard: paint.card };
    this.showTag();
    // A photo no model can map says why before anyone waits for its predictions.
    const unmappable = detail.unmappable ? h("p", { class: "notice", id: "unmappable-reason", role: "status" }, detail.unmappable_reason || "No model can map this photo.") : null;
    // What the reviewer's saves lead to: the next retraining, or the one that runs.
    this.retrain = retrainLineEl(this.project);
    // Notes that do not apply are null: left out (append would write "null").
    root.append(...[toolbar.toolbar, buildScoringNote(rs.scoringNote(detail.for_scoring)), toolbar.reasonsEl, this.retrain.line, unmappable,
      h("div", { class: "review-layout" }, h("div", {}, stage.stageWrap, stage.announce), side)].filter(Boolean));
  }

  mountOverlay() {
    const { detail, ui } = this;
    this.overlay = new GridOverlay(ui.canvas, { width: detail.width, height: detail.height, rows: this.rows, cols: this.cols, classes: this.classes });
    this.zoom = new ZoomView({
      stage: ui.stage, layer: ui.layer, overlay: this.overlay, imageId: this.imageId, width: detail.width, height: detail.height,
      onChange: (v) => {
        const zoom = rs.zoomStatus(v.scale, { stageWidth: ui.stage.clientWidth, imageWidth: detail.width, dpr: window.devicePixelRatio || 1, maxScale: this.zoom.maxScale });
        ui.zoomLevel.textContent = zoom.text;
        ui.zoomOut.disabled = ui.zoomFit.disabled = zoom.atFit;
        ui.zoomIn.disabled = zoom.atMax;
      },
    });
    this.fit = () => {
      const avail = ui.stageWrap.clientWidth - 20;
      // One column: the paint bar at the window's foot takes its height from the photo's.
      const bar = getComputedStyle(ui.paintCard).position === "sticky" ? ui.paintCard.offsetHeight + 12 : 0;
      const maxH = Math.max(240, window.innerHeight - ui.stageWrap.getBoundingClientRect().top - 36 - bar);
      const ratio = detail.width / detail.height;
      const w = Math.min(avail, maxH * ratio);
      ui.stage.style.width = `${Math.floor(w)}px`;
      ui.stage.style.height = `${Math.floor(w / ratio)}px`;
      // Where the tools column starts: at desktop width it ends at the window's foot.
      ui.side.style.setProperty("--side-top", `${Math.round(ui.side.getBoundingClientRect().top + window.scrollY)}px`);
      this.zoom?.refresh();
    };
    this.fit();
    this.ro = new ResizeObserver(this.fit);
    this.ro.observe(ui.stageWrap);
    window.addEventListener("resize", this.fit);
  }

  firstPaint(photo) {
    const { overlay, ui, state } = this;
    overlay.setCells(this.displayAll());
    overlay.drawNow();
    overlay.setOpacity(0.45);
    this.zoom.refresh();
    this.showShownVersion();
    this.refreshFill();
    this.refresh();
    mark("review:interactive");
    ui.canvas.dataset.image = String(this.imageId);
    ui.canvas.dataset.ready = "1";
    const onPhoto = () => {
      mark("review:photo");
      ui.loading.remove();
    };
    if (photo.complete && photo.naturalWidth) onPhoto();
    else {
      photo.addEventListener("load", onPhoto, { once: true });
      photo.addEventListener("error", () => { ui.loading.textContent = "The photo could not be loaded."; }, { once: true });
    }
    overlay.on("paint", (row, col, first) => {
      if (first) this.cells.beginStroke();
      this.cells.paint(row * this.cols + col, state.current);
    });
    overlay.on("strokeEnd", () => this.endStroke());
    overlay.on("strokeCancel", () => {
      this.cells.cancelStroke();
      this.refresh();
    });
    overlay.on("rect", (cells) => {
      this.applyBatch(cells.map((i) => [i, state.current]));
      toast(`Filled ${cells.length} cell${cells.length === 1 ? "" : "s"} with ${this.labelName(state.current)}`);
    });
    overlay.previewLabel = state.current;
    overlay.on("hover", (i, e) => {
      this.lastHover = e;
      this.showHover(i, e);
    });
    overlay.on("cursor", (i) => this.describe(i));
  }

  // ---------- the queue: why this image, where in the order, next/previous

  /** Neighbours for next/previous along `order` (the queue first); also preloads the next photo. */
  placeInQueue(queue, order, queued) {
    const { ui } = this;
    this.showReasons(queue?.items?.find((it) => it.image_id === this.imageId) || null, queue);
    this.nb = neighbours(order, this.imageId);
    const position = rs.queuePosition(this.nb, queued, order.length);
    ui.position.textContent = position.text;
    ui.position.title = position.title;
    ui.prevBtn.disabled = !this.nb.prev;
    ui.nextBtn.disabled = !this.nb.next;
    if (this.nb.next) new Image().src = imageUrl(this.nb.next, "display");
  }

  showReasons(it, q) {
    const { reasonsEl } = this.ui;
    clear(reasonsEl);
    if (!q) return;
    if (!it) {
      if (q.items?.length) reasonsEl.append(h("span", { class: "small muted" }, "Not in the review queue: no unreviewed cell with a prediction."));
      return;
    }
    reasonsEl.append(h("span", { class: "small muted" }, "Why review this image:"));
    for (const r of it.reasons || []) {
      reasonsEl.append(h("span", { class: `chip reason ${r.code}`, "data-reason": r.code, title: r.detail }, rs.reasonText(r, it)));
    }
    if (!it.reasons?.length) reasonsEl.append(h("span", { class: "chip reason" }, "ranked by uncertainty"));
    const major = edits.majorityLabel(this.displayAll().map((d) => d.label), this.classes.length);
    if ((it.reasons || []).some((r) => r.code === "contradicts_label") && major !== null && major !== this.detail.label) {
      // The fix is often the tag, not the cells: offer it where the contradiction is said.
      reasonsEl.append(h("button", { class: "btn small", type: "button", id: "retag-majority",
        onclick: () => { this.ui.tagSelect.value = String(major); this.setTag(major); } }, `Tag as ${this.classes[major].name}`));
    }
    const spots = rs.queueSpots(it, this.rows, this.cols);
    this.overlay.setFocus(spots.map((c) => c.row * this.cols + c.col));
    if (spots.length) {
      reasonsEl.append(h("span", { class: "small muted", id: "queue-cells" },
        `Outlined in orange: the ${spots.length} cell${spots.length === 1 ? "" : "s"} the models are least sure about`,
        ` (${spots.map((c) => `R${c.row + 1} C${c.col + 1}`).join(", ")}).`));
    }
  }

  async go(delta) {
    const target = delta > 0 ? this.nb?.next : this.nb?.prev;
    if (!target) return;
    // Save on the way: the next image opens only once this one is safe.
    if (this.cells.dirty().length && !(await this.save())) return;
    navigate(`/p/${this.project.id}/review/${target}`);
  }

  // ---------- editing

  display(i) {
    return edits.displayCell(this.cells.edits[i], this.layers[this.state.source], i);
  }

  displayAll() {
    return Array.from({ length: this.n }, (_, i) => this.display(i));
  }

  cellChanged(i) {
    this.overlay.setCell(Math.floor(i / this.cols), i % this.cols, this.display(i));
    if (i === this.overlay.hover && this.lastHover) this.showHover(i, this.lastHover);
  }

  labelName(l) {
    return rs.labelName(this.classes, l);
  }

  refresh() {
    this.refreshCounts();
    this.refreshButtons();
    this.refreshPreview();
  }

  /** What accepting at the slider's threshold would do (nothing to say for the human layer). */
  refreshPreview() {
    const layer = this.layers[this.state.source];
    this.ui.acceptPreview.hidden = !layer;
    if (layer) this.ui.acceptPreview.textContent = rs.acceptPreviewText(edits.acceptPreview(this.cells.edits, layer, this.state.threshold), this.state.threshold, Boolean(layer.version?.metrics?.calibration?.checked));
  }

  endStroke() {
    this.cells.endStroke();
    this.refresh();
  }

  applyBatch(changes) {
    this.cells.applyBatch(changes);
    this.refresh();
  }

  undo() {
    if (this.cells.undo()) this.refresh();
  }

  redo() {
    if (this.cells.redo()) this.refresh();
  }

  accept(min) {
    const layer = this.layers[this.state.source];
    if (!layer) {
      const models = this.sources.filter(([k]) => k !== "human").map(([, title]) => title).join(", ");
      toast(`Choose a model's labels first (${models}): there is nothing to accept in the human layer.`, "bad");
      return;
    }
    const changes = edits.acceptChanges(this.cells.edits, layer, min);
    this.applyBatch(changes);
    this.state.acceptedFrom = layer;
    toast(changes.length ? `Accepted ${changes.length} cell${changes.length === 1 ? "" : "s"} from ${layer.name}` : "No unreviewed cell reaches that confidence.");
  }

  async clearAll() {
    const changes = edits.clearChanges(this.cells.edits);
    if (!changes.length) return;
    const ok = await dialog({ title: "Clear the review of this image?", body: h("p", {}, `${changes.length} reviewed cells become unreviewed (you can undo before saving).`),
      buttons: [{ label: "Keep", value: false }, { label: "Clear", value: true, danger: true, primary: true }] });
    if (ok) this.applyBatch(changes);
  }

  fillUnreviewed() {
    const label = this.state.current;
    const changes = edits.fillChanges(this.cells.edits, label);
    this.applyBatch(changes);
    toast(changes.length ? `Filled ${changes.length} unreviewed cell${changes.length === 1 ? "" : "s"} with ${this.labelName(label)}` : "Every cell is reviewed already.");
  }

  pick(i) {
    if (i !== UNCLASSIFIED && (i < 0 || i >= this.classes.length)) return;
    if (i === UNCLASSIFIED && !this.project.unclassified_cells) return;
    this.state.current = i;
    this.overlay.previewLabel = i;
    this.refreshFill();
    for (const b of this.ui.picker.querySelectorAll(".class-btn")) b.setAttribute("aria-checked", String(Number(b.dataset.class) === i));
  }

  setSource(key) {
    if (key !== "human" && !this.layers[key]) return;
    this.state.source = key;
    for (const b of this.ui.sourceSwitch.querySelectorAll("button")) b.setAttribute("aria-checked", String(b.dataset.source === key));
    this.overlay.setCells(this.displayAll());
    this.ui.acceptAllBtn.disabled = this.ui.acceptAboveBtn.disabled = key === "human";
    this.refreshPreview();
    this.showShownVersion();
  }

  /** Show the next (or previous) source this image has; returns its key. */
  stepSource(forward) {
    const next = rs.stepSource(rs.shownSources(this.sources, this.layers), this.state.source, forward);
    this.setSource(next);
    return next;
  }

  async setTag(label) {
    const { detail, imageId, ui } = this;
    const before = detail.label ?? null;
    try {
      if (label === null) await api.del(`/images/${imageId}/label`);
      else await api.put(`/images/${imageId}/label`, { label });
      detail.label = label;
      this.showTag();
      toast(label === null ? "Image tag removed" : `Image tagged ${this.classes[label].name}`, "ok");
      // The reasons (e.g. "contradicts its label") depend on the tag: ask again.
      const q = await reviewQueue(this.project.id).catch(() => null);
      this.showReasons(q?.items?.find((it) => it.image_id === imageId) || null, q);
    } catch (err) {
      ui.tagSelect.value = before ?? "";
      toast(`Tag not changed: ${err.message}`, "bad");
    }
  }

  // ---------- what the panels show

  showTag() {
    const label = this.detail.label;
    this.ui.tagDot.style.background = label != null ? this.classes[label]?.colour : "transparent";
  }

  refreshFill() {
    this.ui.fillBtn.textContent = `Fill unreviewed cells with ${this.labelName(this.state.current)}`;
  }

  setOverlayHidden(hidden) {
    const { ui } = this;
    this.overlay.setHidden(hidden);
    if (hidden) ui.hover.hidden = true;
    ui.hideBtn.setAttribute("aria-pressed", String(hidden));
    ui.hideBtn.firstChild.textContent = hidden ? "Show grid " : "Hide grid ";
    ui.canvas.dataset.hidden = hidden ? "1" : "0";
  }

  /** Drags fill rectangles (on) or paint the cells crossed (off). */
  setRectMode(on) {
    this.overlay.rectMode = on;
    for (const b of this.ui.modeSwitch.querySelectorAll("button")) {
      const picked = (b.dataset.mode === "rect") === on;
      b.setAttribute("aria-checked", String(picked));
      b.tabIndex = picked ? 0 : -1;
    }
  }

  setPanMode(on) {
    this.overlay.panMode = on;
    this.ui.panBtn.setAttribute("aria-pressed", String(on));
    this.ui.stage.classList.toggle("pan-mode", on);
  }

  showShownVersion() {
    const { ui, state, classes } = this;
    const layer = this.layers[state.source];
    if (!layer) {
      ui.shownVersion.textContent = state.source === "human" ? "Showing reviewed cells only." : "";
      ui.chanceWarning.hidden = true;
      ui.noveltyWarning.hidden = true;
      return;
    }
    const v = layer.version;
    ui.shownVersion.textContent = `Showing ${layer.name}${v?.name ? ` (${v.name})` : ""}${v?.created_at ? `, trained ${v.created_at.slice(0, 10)}` : ""}.`;
    // Confidences near 1/number of classes: the model has hardly learnt anything yet.
    const chance = nearChance(layer.conf, classes.length);
    ui.chanceWarning.hidden = !chance;
    if (chance) {
      ui.chanceWarning.textContent = `Model barely trained: its confidence averages ${fmtPct(chance.mean)}, close to the ${fmtPct(chance.chance)} of a guess among ${classes.length} classes. Treat its cells as rough suggestions; train longer or review more cells.`;
    }
    const unlike = noveltyWarning(layer.novelty);
    ui.noveltyWarning.hidden = !unlike;
    ui.noveltyWarning.textContent = unlike || "";
  }

  refreshCounts() {
    const { ui } = this;
    const tally = edits.tallyLabels(this.cells.edits, this.classes.length);
    tally.counts.forEach((v, i) => { ui.countEls[i].textContent = v ? String(v) : ""; });
    ui.unclassifiedCount.textContent = tally.hidden ? String(tally.hidden) : "";
    ui.progress.textContent = `${tally.reviewed} of ${plural(this.n, "cell")} reviewed`;
  }

  refreshButtons() {
    const { ui, state } = this;
    const dirty = this.cells.dirty().length;
    ui.undoBtn.disabled = !this.cells.undoStack.length;
    ui.redoBtn.disabled = !this.cells.redoStack.length;
    ui.saveBtn.disabled = state.saving || !dirty;
    const status = rs.saveStatus({ saving: state.saving, stale: state.stale, dirty });
    ui.saveState.className = status.className;
    ui.saveState.textContent = status.text;
    ui.reloadBtn.hidden = !state.stale || Boolean(dirty);
    ui.acceptAllBtn.disabled = ui.acceptAboveBtn.disabled = state.source === "human";
  }

  // ---------- hover and keyboard description

  describe(i) {
    this.ui.announce.textContent = rs.cellDescription(i, { cols: this.cols, label: this.cells.edits[i], layers: this.layers, classes: this.classes, sources: this.sources });
  }

  showHover(i, e) {
    if (i < 0 || this.overlay.invisible) {
      this.ui.hover.hidden = true;
      return;
    }
    const label = this.cells.edits[i];
    showHoverCard(this.ui, e, {
      title: `Row ${Math.floor(i / this.cols) + 1}, column ${(i % this.cols) + 1}`,
      reviewed: label !== null ? `Reviewed: ${this.labelName(label)}` : "Not reviewed",
      rows: rs.modelLayerKeys(this.sources, this.layers).map((key) => {
        const layer = this.layers[key];
        return { name: layer.name, cls: this.classes[layer.labels[i]], conf: layer.conf[i] };
      }),
    });
  }

  // ---------- saving

  payload(cells) {
    const layer = this.layers[this.state.source];
    const context = { edits: this.cells.edits, cols: this.cols, layer, acceptedFrom: this.state.acceptedFrom };
    return { base_version: this.cells.version, cells: cells.map((i) => edits.cellPayload(i, context)) };
  }

  async save() {
    const { state } = this;
    const changed = this.cells.dirty();
    if (!changed.length || state.saving) return true;
    state.saving = true;
    this.refreshButtons();
    try {
      const res = await api.put(`/images/${this.imageId}/cells`, this.payload(changed));
      this.cells.adoptServer(res);
      state.stale = null;
      this.channel?.postMessage({ imageId: this.imageId, version: res.version });
      state.saving = false;
      this.refreshButtons();
      const started = Object.entries(res.trainings_started || {});
      announceRetrain(res.retraining, this.project);
      toast(started.length
        ? `Saved. ${retrainLine(res.retraining) || `Retraining started (${started.map(([k, id]) => `${kindTitle(this.kinds, k)} job #${id}`).join(", ")}).`} A notice says what became of it.`
        : "Saved", "ok", { carry: started.length > 0 });
      return true;
    } catch (err) {
      state.saving = false;
      this.refreshButtons();
      if (err instanceof ApiError && err.status === 409) return this.merge(err.problem);
      this.ui.saveState.className = "save-state error";
      this.ui.saveState.textContent = "Not saved";
      toast(`Not saved: ${err.message}`, "bad");
      return false;
    }
  }

  /** Another reviewer, or this user in another tab, saved first: show their changes and
   *  let the user pick per cell. */
  async merge(problem) {
    const current = problem?.current ?? problem;
    if (!current?.cells) {
      toast("Someone else changed this image; reload it to see their version.", "bad");
      return false;
    }
    const { cells } = this;
    const { result, labels, theirs } = await askMerge({
      current, base: cells.base, edits: cells.edits, version: cells.version, cols: this.cols, classes: this.classes, me: this.me,
    });
    cells.base = theirs;
    cells.baseCells = current.cells;
    cells.version = current.version;
    this.state.stale = null;
    cells.replaceAll(labels);
    this.refresh();
    if (result === null) return false;
    return cells.dirty().length ? this.save() : true;
  }

  // A tab goes stale when the image is saved elsewhere: another tab of this browser says
  // so at once (BroadcastChannel); any other change is found when the tab is looked at
  // again. A stale tab never claims "Saved".
  async checkStale() {
    const { state } = this;
    if (state.saving) return;
    try {
      const cur = await api.get(`/images/${this.imageId}/cells`);
      if (cur.version > this.cells.version && !state.saving) {
        state.stale = rs.staleText(cur, this.me);
        state.latest = cur;
        this.refreshButtons();
      }
    } catch {
      /* offline: checked again next time the tab is looked at */
    }
  }

  loadLatest() {
    const cur = this.state.latest;
    if (!cur) return;
    this.cells.adoptServer(cur);
    this.state.stale = null;
    this.cells.replaceAll(this.cells.base);
    this.refresh();
  }

  // ---------- listeners

  /** The grid's own keys: arrows move the cursor (Shift paints), Space paints, Delete unreviews. */
  onGridKey(e) {
    const { overlay } = this;
    const cur = Math.max(overlay.cursor, 0);
    const moved = rs.gridMove(e.key, cur, this.rows, this.cols);
    if (moved !== null) {
      overlay.setCursor(moved, true);
      if (e.shiftKey) this.applyBatch([[moved, this.state.current]]);
      e.preventDefault();
    } else if (e.key === " " || e.key === "Enter" || e.key === "Delete" || e.key === "Backspace") {
      const paintsClass = e.key === " " || e.key === "Enter";
      this.applyBatch([[cur, paintsClass ? this.state.current : null]]);
      this.describe(cur);
      e.preventDefault();
    }
  }

  onKey(e) {
    if (document.querySelector("dialog[open]")) return;
    if (isTyping(e)) return;
    const key = rs.reviewKeyAction(e, { unclassified: this.project.unclassified_cells });
    if (!key) return;
    if (key.prevent) e.preventDefault();
    const actions = {
      save: () => this.save(),
      undo: () => this.undo(),
      redo: () => this.redo(),
      pick: () => this.pick(key.arg),
      toggleGrid: () => this.setOverlayHidden(!this.overlay.hidden),
      togglePan: () => this.setPanMode(!this.overlay.panMode),
      zoomIn: () => this.zoom.zoomBy(1.6),
      zoomOut: () => this.zoom.zoomBy(1 / 1.6),
      fit: () => this.zoom.fit(),
      next: () => this.go(1),
      prev: () => this.go(-1),
      acceptAbove: () => this.accept(this.state.threshold),
      acceptAll: () => this.accept(0),
      nextSource: () => this.stepSource(true),
      unclassifiedOff: () => toast("U does nothing here: this project has no Unclassified cells. A project admin can allow them in Settings (“Allow Unclassified cells”).", "warn"),
    };
    actions[key.action]();
  }

  listen() {
    const { canvas } = this.ui;
    const { overlay } = this;
    canvas.addEventListener("focus", () => {
      // Keyboard focus shows the cell cursor; a mouse click does not.
      if (canvas.matches(":focus-visible")) overlay.setCursor(Math.max(overlay.cursor, 0), true);
    });
    canvas.addEventListener("keyup", () => {
      if (!overlay.showCursor) overlay.setCursor(Math.max(overlay.cursor, 0), true);
    });
    canvas.addEventListener("blur", () => overlay.setCursor(overlay.cursor, false));
    canvas.addEventListener("keydown", (e) => this.onGridKey(e));
    this.onKeyListener = (e) => this.onKey(e);
    document.addEventListener("keydown", this.onKeyListener);
    this.beforeUnload = (e) => {
      if (this.cells.dirty().length) {
        e.preventDefault();
        e.returnValue = "";
      }
    };
    window.addEventListener("beforeunload", this.beforeUnload);
    this.channel = "BroadcastChannel" in window ? new BroadcastChannel("seagrass.review") : null;
    if (this.channel) {
      this.channel.onmessage = (e) => {
        if (e.data?.imageId === this.imageId && e.data.version > this.cells.version) this.checkStale();
      };
    }
    this.onFocus = () => this.checkStale();
    this.onVisible = () => { if (document.visibilityState === "visible") this.checkStale(); };
    window.addEventListener("focus", this.onFocus);
    document.addEventListener("visibilitychange", this.onVisible);
  }

  destroy() {
    this.retrain.stop();
    document.removeEventListener("keydown", this.onKeyListener);
    window.removeEventListener("focus", this.onFocus);
    document.removeEventListener("visibilitychange", this.onVisible);
    this.channel?.close();
    this.zoom.destroy();
    window.removeEventListener("beforeunload", this.beforeUnload);
    window.removeEventListener("resize", this.fit);
    this.ro.disconnect();
    this.overlay.destroy();
    const dirty = this.cells.dirty();
    if (dirty.length) {
      // Leaving by the nav bar: keep the work, say what was kept and offer its undo.
      saveOnLeave({ imageId: this.imageId, filename: this.detail.original_filename, body: this.payload(dirty), dirty, before: this.cells.baseCells, cols: this.cols });
    }
  }
}
