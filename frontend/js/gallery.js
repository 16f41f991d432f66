// Gallery: virtualised thumbnail grid (only visible rows exist in the DOM, so 10 000
// images scroll smoothly), filters and sort, multi-select, bulk and keyboard tagging.
// The state without DOM is in gallery-state.js, the grid in gallery-grid.js, the panels
// in gallery-panel.js.

import { api } from "./api.js";
import { h, clear, toast, isTyping, debounce } from "./ui.js";
import { loadImages, saveImageOrder, imageConfidence, reviewQueue, onImagesChanged } from "./data.js";
import { navigate } from "./state.js";
import { editMetadata } from "./metadata-edit.js";
import * as gs from "./gallery-state.js";
import { VirtualGrid } from "./gallery-grid.js";
import { buildFilters, buildBulkBar, drawSteps } from "./gallery-panel.js";
import { workflowSteps } from "./next-step.js";
import { readNextStep, tagKeys } from "./next-step-view.js";
import { unmappableNote } from "./unmappable.js";

export async function render(root, ctx) {
  const screen = new GalleryScreen(root, ctx.project);
  await screen.reload();
  screen.loadConfidence();
  screen.ui.scroller.focus({ preventScroll: true });
  return () => screen.destroy();
}

class GalleryScreen {
  constructor(root, project) {
    this.project = project;
    this.classes = project.classList;
    const restored = gs.restoreFilters(JSON.parse(sessionStorage.getItem(this.storageKey()) || "{}"));
    this.filters = restored.filters;
    this.sortKey = restored.sortKey;
    this.all = [];
    this.view = [];
    // File names that more than one loaded image has (shown with their folder).
    this.sharedNames = new Set();
    this.conf = new Map();
    this.confModel = null;
    this.selection = new gs.Selection();
    this.loadToken = 0;
    this.doneLoading = false;
    // Images an upload stored or tagged while the gallery is open, waiting to be read.
    this.changedIds = [];
    this.merging = false;
    this.stepsToken = 0;
    this.build(root);
    this.grid = new VirtualGrid(this, { scroller: this.ui.scroller, inner: this.ui.inner, classes: this.classes, total: project.rows * project.cols });
    this.stopListening = onImagesChanged(project.id, (ids) => this.mergeChanged(ids));
    this.listen();
  }

  storageKey() {
    return `seagrass.gallery.${this.project.id}`;
  }

  build(root) {
    const { project, classes } = this;
    const filters = buildFilters(classes, this.filters, this.sortKey);
    const bulk = buildBulkBar(this, classes);
    const inner = h("div", { class: "vgrid-inner" });
    const scroller = h("div", {
      class: "vgrid-scroller", id: "gallery-grid", tabindex: "0", role: "listbox", "aria-multiselectable": "true",
      "aria-label": "Images. Arrow keys move, number keys tag, Enter opens the review.",
    }, inner);
    const emptyEl = h("div", { class: "empty", hidden: true });
    const steps = h("ol", { class: "steps", "aria-label": "Survey workflow" });
    const nextText = h("p", { class: "small next-step", id: "gallery-next", "aria-live": "polite" });
    const unmappableBox = h("div", { id: "gallery-unmappable" });
    // Legend: the classes and their keys.
    const legend = h("div", { class: "legend" },
      ...classes.map((c) => h("span", { class: "chip" }, h("span", { class: "dot", style: { background: c.colour } }), c.index < 9 ? `${c.index + 1} · ${c.name}` : c.name)));
    const servingLine = h("p", { class: "small muted", id: "gallery-serving" });
    // The project's next step (drawSteps fills it); the review link shows once a model
    // made patch maps to review, and leads when reviewing is what comes next.
    const nextLink = h("a", { class: "btn primary", href: "#", id: "next-step", hidden: true });
    // The review screen opens at the head of the review queue when there is one.
    const reviewLink = h("a", { class: "btn", href: `#/p/${project.id}/review`, id: "open-queue", hidden: true }, "Review patch maps");
    reviewQueue(project.id).then((q) => {
      if (!q?.total) return;
      reviewLink.textContent = `Review queue · ${q.total}`;
      reviewLink.title = "Images the models are least sure about, label contradictions first" +
        (q.for_scoring ? `; ${q.for_scoring} of them are set aside for scoring (every fourth, from the first): they check new models and are never used to train` : "");
    }).catch(() => {});
    root.append(
      h("div", { class: "page-head gallery-head" },
        h("div", { class: "grow" }, h("h1", {}, "Gallery"),
          h("p", {}, "Tag each photo with its main class; the models turn tags into patch maps.")),
        h("a", { class: "btn", href: `#/p/${project.id}/upload` }, "Upload more"),
        reviewLink, nextLink),
      steps,
      nextText,
      unmappableBox,
      h("div", { class: "gallery-layout" }, filters.panel, h("div", {}, bulk.bulk, h("div", { class: "gallery-meta" }, legend, servingLine), emptyEl, scroller)),
    );
    this.ui = { ...filters, ...bulk, inner, scroller, emptyEl, steps, unmappableBox, servingLine, nextLink, nextText, reviewLink };
  }

  /** Where the project stands, whatever the filter shows, and the button to what comes next. */
  async drawSteps() {
    const token = ++this.stepsToken;
    const read = await readNextStep(this.project);
    if (!read || token !== this.stepsToken) return;
    const { progress, next } = read;
    const { nextLink, nextText, reviewLink } = this.ui;
    nextText.textContent = `Next: ${next.text}`;
    drawSteps(this.ui.steps, workflowSteps(progress, { pid: this.project.id, keys: tagKeys(this.project) }));
    const reviewing = next.key === "review" || next.key === "cover";
    reviewLink.hidden = progress.models === 0;
    reviewLink.classList.toggle("primary", reviewing);
    nextLink.hidden = reviewing || next.href.endsWith("/gallery");
    nextLink.textContent = next.action;
    nextLink.href = next.href;
    await this.drawUnmappable();
  }

  /** The photos no model can map, each with why; kept open across redraws once opened. */
  async drawUnmappable() {
    const whole = gs.hasFilter(this.filters) ? await loadImages(this.project.id).catch(() => this.all) : this.all;
    const open = this.ui.unmappableBox.querySelector("details")?.open;
    const note = unmappableNote(gs.unmappablePhotos(whole), this.project.id, "unmappable-note");
    if (note) note.open = Boolean(open);
    clear(this.ui.unmappableBox).append(...(note ? [note] : []));
  }

  // ---------- data

  async reload() {
    const token = ++this.loadToken;
    this.doneLoading = false;
    sessionStorage.setItem(this.storageKey(), JSON.stringify({ ...this.filters, sort: this.sortKey }));
    this.ui.countEl.textContent = "Loading…";
    await loadImages(this.project.id, gs.listQuery(this.filters), (items, done) => {
      if (token !== this.loadToken) return;
      this.all = items;
      this.doneLoading = done;
      this.apply();
    });
  }

  // New images are read by the keyset cursor past the newest shown, tagged ones one by
  // one. One read at a time; what arrives meanwhile waits for the next.
  async mergeChanged(ids) {
    this.changedIds.push(...ids);
    if (this.merging) return;
    this.merging = true;
    try {
      while (this.changedIds.length && this.doneLoading) {
        const token = this.loadToken;
        const batch = new Set(this.changedIds.splice(0));
        const known = new Map(this.all.map((it) => [it.id, it]));
        const newest = this.all.reduce((max, it) => Math.max(max, it.id), 0);
        const [added, reread] = await Promise.all([
          [...batch].some((id) => !known.has(id)) ? loadImages(this.project.id, gs.listQuery(this.filters), () => {}, undefined, newest) : [],
          Promise.all([...batch].filter((id) => known.has(id)).map((id) => api.get(`/images/${id}`))),
        ]);
        if (token !== this.loadToken) continue; // the filters changed: the reload has them all
        for (const it of reread) Object.assign(known.get(it.id), { label: it.label, label_name: it.label_name, unmappable: it.unmappable, unmappable_reason: it.unmappable_reason });
        this.all = this.all.concat(added.filter((it) => !known.has(it.id)));
        this.apply();
      }
    } catch (err) {
      toast(`Gallery not refreshed: ${err.message}`, "warn");
    } finally {
      this.merging = false;
    }
  }

  /** Re-sort and re-show everything loaded (after a page, a merge or a new sort). */
  apply() {
    const { ui, project } = this;
    const keepId = this.view[this.selection.focus]?.id;
    this.view = gs.sortedView(this.all, this.sortKey, this.conf);
    this.selection.follow(this.view, keepId);
    this.sharedNames = gs.sharedFileNames(this.all);
    clear(ui.siteList).append(...gs.siteNames(this.all).map((s) => h("option", { value: s })));
    this.refreshCount();
    ui.emptyEl.hidden = this.view.length > 0;
    ui.scroller.hidden = this.view.length === 0;
    if (!this.view.length) {
      clear(ui.emptyEl).append(this.all.length === 0 && !gs.hasFilter(this.filters)
        ? h("div", {}, h("h2", {}, "No images yet"), h("p", {}, "Upload a survey folder to start."),
          h("a", { class: "btn primary", href: `#/p/${project.id}/upload` }, "Upload images"))
        : h("div", {}, h("h2", {}, "No image matches these filters")));
    }
    if (this.doneLoading) {
      saveImageOrder(project.id, this.view.map((it) => it.id));
      this.drawSteps();
    }
    this.grid.layout();
  }

  /** Confidence comes from a second, slower read; the grid is usable before it lands. */
  loadConfidence() {
    imageConfidence(this.project.id).then((res) => {
      this.conf = res.byImage;
      this.confModel = res.model;
      this.ui.servingLine.textContent = res.model ? `Predictions by ${res.model.label}` : "No model serves this project yet: press Train on the Models screen.";
      this.drawSteps();
      if (this.sortKey === "uncertain") this.apply();
      else this.grid.paint();
    }).catch(() => {});
  }

  refreshCount() {
    this.ui.countEl.textContent = gs.countText(this.view.length, this.doneLoading, this.all.filter(gs.isTagged).length);
  }

  showSelectionCount() {
    const { size } = this.selection.selected;
    this.ui.selInfo.textContent = size ? `${size} selected` : "";
  }

  // ---------- tagging

  async tagImages(list, label) {
    const { classes } = this;
    if (!list.length) {
      toast("Select images first (click, Space, or Shift+arrows).");
      return false;
    }
    const before = list.map((it) => [it, it.label, it.label_name]);
    for (const it of list) {
      it.label = label;
      it.label_name = label === null ? null : classes[label].name;
    }
    this.grid.paint();
    this.refreshCount();
    try {
      if (list.length === 1) {
        if (label === null) await api.del(`/images/${list[0].id}/label`);
        else await api.put(`/images/${list[0].id}/label`, { label });
      } else {
        await api.post(`/projects/${this.project.id}/image-labels`, { items: list.map((it) => ({ image_id: it.id, label })) });
      }
      if (list.length > 1) toast(`Tagged ${list.length} images as ${label === null ? "untagged" : classes[label].name}`, "ok");
      this.drawSteps();
      return true;
    } catch (err) {
      for (const [it, l, n] of before) {
        it.label = l;
        it.label_name = n;
      }
      this.grid.paint();
      this.refreshCount();
      toast(`Tag not saved: ${err.message}`, "bad");
      return false;
    }
  }

  async editSelected() {
    const list = this.selection.targets(this.view, true);
    if (!list.length) {
      toast("Select images first (click, Space, or Shift+arrows).");
      return;
    }
    if (await editMetadata(this.project, list)) {
      this.grid.invalidate();
      this.grid.paint();
    }
  }

  // ---------- keys and pointer

  moveFocus(to, extend = false) {
    if (!this.selection.moveFocus(this.view, to, extend)) return;
    this.grid.ensureVisible();
    this.grid.paint();
  }

  openReview(id) {
    saveImageOrder(this.project.id, this.view.map((it) => it.id));
    navigate(`/p/${this.project.id}/review/${id}`);
  }

  onKey(e) {
    if (isTyping(e)) return;
    const { selection, view, grid } = this;
    const key = e.key;
    const to = gs.navigationTarget(key, { focus: selection.focus, cols: grid.cols, perPage: grid.rowsPerPage() * grid.cols, total: view.length });
    const cur = view[selection.focus];
    if (to !== null) this.moveFocus(to, e.shiftKey);
    else if (key === " ") {
      if (cur) {
        selection.toggle(cur.id);
        selection.anchor = selection.focus;
        grid.paint();
      }
    } else if (key === "Enter") {
      if (cur) this.openReview(cur.id);
    } else if ((e.ctrlKey || e.metaKey) && key.toLowerCase() === "a") {
      selection.selectAll(view);
      grid.paint();
    } else if (key === "Escape") {
      selection.selected.clear();
      grid.paint();
    } else if (/^[0-9]$/.test(key) && !e.ctrlKey && !e.metaKey && !e.altKey) {
      const label = gs.tagKeyLabel(key, this.classes.length);
      if (label === undefined) return;
      const list = selection.targets(view, false);
      e.preventDefault();
      // Tagging one image moves on to the next at once (optimistic), so a reviewer can
      // type tags as fast as they can look; a failed save reverts and says so.
      if (list.length === 1) this.moveFocus(selection.focus + 1);
      this.tagImages(list, label);
      return;
    } else return;
    e.preventDefault();
  }

  onClick(e) {
    const el = e.target.closest(".tile");
    if (!el) return;
    const i = Number(el.dataset.index);
    const it = this.view[i];
    if (!it) return;
    if (e.shiftKey) {
      this.moveFocus(i, true);
    } else {
      if (e.ctrlKey || e.metaKey || e.target.classList.contains("sel")) this.selection.toggle(it.id);
      this.selection.focusOn(i);
      this.grid.paint();
    }
    this.ui.scroller.focus({ preventScroll: true });
  }

  onFilter() {
    const { ui, filters } = this;
    filters.tag = ui.tagSel.value;
    filters.review = ui.reviewSel.value;
    filters.site = ui.siteInput.value.trim();
    filters.filename = ui.nameInput.value.trim();
    filters.confMax = ui.confSel.value;
    this.selection.selected.clear();
    this.selection.focus = 0;
    this.reload().catch((err) => toast(err.message, "bad"));
  }

  listen() {
    const { ui, grid } = this;
    ui.scroller.addEventListener("scroll", () => grid.schedule(), { passive: true });
    ui.scroller.addEventListener("keydown", (e) => this.onKey(e));
    ui.inner.addEventListener("click", (e) => this.onClick(e));
    ui.inner.addEventListener("dblclick", (e) => {
      const el = e.target.closest(".tile");
      if (el) this.openReview(el.dataset.id);
    });
    const onFilter = () => this.onFilter();
    ui.tagSel.addEventListener("change", onFilter);
    ui.reviewSel.addEventListener("change", onFilter);
    ui.confSel.addEventListener("change", onFilter);
    ui.siteInput.addEventListener("change", onFilter);
    ui.nameInput.addEventListener("input", debounce(onFilter, 300));
    ui.sortSel.addEventListener("change", () => { this.sortKey = ui.sortSel.value; this.apply(); });
    this.ro = new ResizeObserver(() => grid.layout());
    this.ro.observe(ui.scroller);
    this.onResize = () => grid.layout();
    window.addEventListener("resize", this.onResize);
  }

  destroy() {
    this.stopListening();
    window.removeEventListener("resize", this.onResize);
    this.ro.disconnect();
    this.loadToken++;
  }
}
