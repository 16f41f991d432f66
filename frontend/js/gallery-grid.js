// The gallery's virtualised thumbnail grid: only the rows in view exist in the DOM, and
// scrolling moves and refills recycled tiles instead of building new ones, so 10 000
// images scroll smoothly. What the tiles show comes from the screen `s` (gallery.js):
// s.view, s.selection, s.conf, s.confModel, s.sharedNames; each paint calls
// s.showSelectionCount().

import { h } from "./ui.js";
import { imageUrl } from "./data.js";
import { perf } from "./grid-overlay.js";
import { GAP, MIN_TILE, gridMetrics, visibleRange, tileFacts } from "./gallery-state.js";

export class VirtualGrid {
  constructor(s, { scroller, inner, classes, total }) {
    this.s = s;
    this.scroller = scroller;
    this.inner = inner;
    this.classes = classes;
    this.total = total; // cells per image
    this.cols = 1;
    this.tileW = MIN_TILE;
    this.tileH = MIN_TILE;
    this.pool = new Map(); // index -> tile element
    this.spare = []; // recycled tiles
    this.frame = 0;
  }

  fitHeight() {
    // The grid fills the window below its own top edge, so the page itself never scrolls.
    const top = this.scroller.getBoundingClientRect().top + window.scrollY;
    this.scroller.style.height = `${Math.max(320, window.innerHeight - top - 12)}px`;
  }

  /** Size the tiles to the scroller's width and place the view afresh. */
  layout() {
    this.fitHeight();
    Object.assign(this, gridMetrics(this.scroller.clientWidth - 4));
    const rowsN = Math.ceil(this.s.view.length / this.cols);
    this.inner.style.height = `${Math.max(0, rowsN * (this.tileH + GAP) - GAP + 4)}px`;
    for (const el of this.pool.values()) {
      el.hidden = true;
      this.spare.push(el);
    }
    this.pool.clear();
    this.paint();
  }

  schedule() {
    if (!this.frame) this.frame = requestAnimationFrame(() => { this.frame = 0; this.paint(); });
  }

  /** Tiles on screen refilled on the next paint (their data changed underneath). */
  invalidate() {
    for (const el of this.pool.values()) delete el.dataset.sig;
  }

  rowsPerPage() {
    return Math.max(1, Math.floor(this.scroller.clientHeight / (this.tileH + GAP)));
  }

  paint() {
    const t0 = performance.now();
    const { view, selection } = this.s;
    const [first, last] = visibleRange({
      top: this.scroller.scrollTop, height: this.scroller.clientHeight || 600, rowH: this.tileH + GAP, cols: this.cols, total: view.length,
    });
    for (const [i, el] of this.pool) {
      if (i < first || i >= last || !view[i] || Number(el.dataset.id) !== view[i].id) {
        this.pool.delete(i);
        el.hidden = true;
        this.spare.push(el);
      }
    }
    for (let i = first; i < last; i++) {
      let el = this.pool.get(i);
      if (!el) {
        el = this.spare.pop() || this.newTile();
        this.place(el, view[i], i);
        this.pool.set(i, el);
      } else this.updateTile(el, view[i]);
      const sel = selection.selected.has(view[i].id);
      if (el.classList.contains("selected") !== sel) {
        el.classList.toggle("selected", sel);
        el.setAttribute("aria-selected", String(sel));
      }
      if (el.classList.contains("focused") !== (i === selection.focus)) el.classList.toggle("focused", i === selection.focus);
    }
    const cur = view[selection.focus];
    if (cur) this.scroller.setAttribute("aria-activedescendant", `tile-${cur.id}`);
    else this.scroller.removeAttribute("aria-activedescendant");
    this.s.showSelectionCount();
    perf.galleryPaintMs ??= [];
    const spent = perf.galleryPaintMs;
    spent.push(performance.now() - t0);
    if (spent.length > 1000) spent.splice(0, 500);
  }

  newTile() {
    // Fixed children, filled in by updateTile with text and style only (no rebuilds).
    const dot = h("span", { class: "dot" });
    const chipText = document.createTextNode("");
    const chip = h("span", { class: "chip" }, dot, chipText);
    const badge = h("span", { class: "badge" });
    const fname = h("div", { class: "fname" });
    const site = h("span", { class: "small muted site" });
    const confEl = h("span", { class: "conf" });
    const el = h("div", { class: "tile", role: "option", "aria-selected": "false" },
      h("div", { class: "thumb" }, h("img", { alt: "", decoding: "async", draggable: "false" })),
      h("div", { class: "labelchip" }, chip),
      h("div", { class: "review" }, badge),
      h("span", { class: "sel", "aria-hidden": "true" }),
      h("div", { class: "info" }, fname, h("div", { class: "chips" }, site, confEl)));
    el.refs = { dot, chipText, chip, badge, fname, site, conf: confEl, img: el.querySelector("img") };
    this.inner.append(el);
    return el;
  }

  place(el, it, i) {
    const { cols, tileW, tileH } = this;
    const row = Math.floor(i / cols);
    const col = i % cols;
    el.id = `tile-${it.id}`;
    el.dataset.id = String(it.id);
    el.dataset.index = String(i);
    el.dataset.sig = "";
    el.style.width = `${tileW}px`;
    el.style.height = `${tileH}px`;
    el.style.transform = `translate(${col * (tileW + GAP)}px, ${row * (tileH + GAP)}px)`;
    const img = el.refs.img;
    const src = imageUrl(it.id, "thumbnail");
    if (img.getAttribute("src") !== src) {
      // Blank first so a recycled tile never flashes the previous photo.
      img.removeAttribute("src");
      img.setAttribute("src", src);
    }
    el.hidden = false;
    this.updateTile(el, it);
  }

  updateTile(el, it) {
    const { conf, confModel, sharedNames } = this.s;
    const f = tileFacts(it, { classes: this.classes, conf, confModel, sharedNames, total: this.total });
    if (el.dataset.sig === f.sig) return;
    el.dataset.sig = f.sig;
    const r = el.refs;
    r.chipText.data = f.label ? f.label.name : "untagged";
    r.dot.hidden = !f.label;
    r.dot.style.background = f.label ? f.label.colour : "";
    r.chip.style.borderColor = f.label ? f.label.colour : "";
    r.chip.classList.toggle("muted", !f.label);
    r.badge.className = f.badgeClass;
    r.badge.title = f.badgeTitle;
    r.badge.textContent = f.badgeText;
    r.fname.textContent = f.name;
    r.fname.title = f.nameTitle;
    r.site.textContent = it.site || "";
    r.conf.textContent = f.conf;
    r.conf.title = f.confTitle;
    el.setAttribute("aria-label", f.ariaLabel);
  }

  /** Scroll so the focused tile is in view. */
  ensureVisible() {
    const { scroller, tileH } = this;
    const row = Math.floor(this.s.selection.focus / this.cols);
    const top = row * (tileH + GAP);
    if (top < scroller.scrollTop) scroller.scrollTop = top;
    else if (top + tileH > scroller.scrollTop + scroller.clientHeight) scroller.scrollTop = top + tileH - scroller.clientHeight + 4;
  }
}
