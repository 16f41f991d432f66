// The review grid: one canvas over the photo. Cells are laid out from the image's own
// pixel size with the same split as ml/grid.py (numpy array_split), then scaled to the
// displayed size, so boxes match the server's exactly. Changes are batched into one
// requestAnimationFrame and only the changed cells are repainted, which keeps a paint
// stroke well inside one frame even on big grids. A view (scale and offset, from the
// zoom) maps image pixels to the canvas, so the grid stays registered with the photo.

import { hexToRgb, inkFor } from "./palette.js";
import { splitBounds, UNCLASSIFIED } from "./grid-geometry.js";

// Re-exported: the screens that draw the grid import them with it.
export { splitBounds, UNCLASSIFIED };

const UNCLASSIFIED_STYLE = { rgb: "70, 70, 78", ink: "#fff", code: "?", name: "Unclassified" };

/** Performance marks the browser tests read (window.__seagrassPerf). */
window.__seagrassPerf ??= { marks: {}, paintFrames: [], drawMs: [] };
export const perf = window.__seagrassPerf;
export function mark(name) {
  perf.marks[name] = performance.now();
}

export class GridOverlay {
  /**
   * @param {HTMLCanvasElement} canvas
   * @param {{width:number,height:number,rows:number,cols:number,
   *          classes:{name:string,colour:string,code:string}[]}} spec
   */
  constructor(canvas, spec) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d", { alpha: true });
    this.spec = spec;
    this.rows = spec.rows;
    this.cols = spec.cols;
    this.rowBounds = splitBounds(spec.height, spec.rows);
    this.colBounds = splitBounds(spec.width, spec.cols);
    this.cells = new Array(this.rows * this.cols).fill(null).map(() => ({ label: null, reviewed: false, conf: null }));
    this.opacity = 0.45;
    this.hidden = false; // the "hide overlay" key: nothing drawn, like opacity 0
    this.view = { scale: 1, tx: 0, ty: 0 }; // CSS px: screen = t + scale * fitted
    this.panMode = false; // dragging pans (the zoom handles it) instead of painting
    this.rectMode = false; // every drag fills a rectangle, as Shift+drag does
    this.preview = new Set(); // cells of the rectangle being dragged out
    this.previewLabel = null;
    this.rectStart = -1;
    this.clearFirst = false;
    this.hover = -1;
    this.cursor = -1;
    this.showCursor = false;
    this.focus = new Set(); // cells the review queue points at
    this.dirty = new Set();
    this.frameRequested = false;
    this.inputStart = 0;
    this.listeners = { paint: [], hover: [], strokeEnd: [], strokeCancel: [], cursor: [], rect: [] };
    this.painting = false;
    this.lastPainted = -1;
    this.classStyles = [];
    this.setClasses(spec.classes);
    this.hatch = null;
    this.resize = this.resize.bind(this);
    this.observer = new ResizeObserver(this.resize);
    this.observer.observe(canvas);
    this.bindPointer();
    this.resize();
  }

  on(event, fn) {
    this.listeners[event].push(fn);
  }

  emit(event, ...args) {
    for (const fn of this.listeners[event]) fn(...args);
  }

  setClasses(classes) {
    this.classStyles = classes.map((c) => {
      const [r, g, b] = hexToRgb(c.colour);
      return { rgb: `${r}, ${g}, ${b}`, ink: inkFor(c.colour), code: c.code, name: c.name };
    });
    this.redrawAll();
  }

  destroy() {
    this.observer.disconnect();
    this.listeners = { paint: [], hover: [], strokeEnd: [], strokeCancel: [], cursor: [], rect: [] };
  }

  index(row, col) {
    return row * this.cols + col;
  }

  /** Replace every cell: [{label:int|null, reviewed:bool, conf:number|null}] row-major. */
  setCells(cells) {
    for (let i = 0; i < this.cells.length; i++) this.cells[i] = { ...this.cells[i], ...(cells[i] || {}) };
    this.redrawAll();
  }

  /** Change one cell and schedule its repaint. */
  setCell(row, col, patch) {
    const i = this.index(row, col);
    this.cells[i] = { ...this.cells[i], ...patch };
    this.invalidate(i);
  }

  setOpacity(value) {
    this.opacity = value;
    this.redrawAll();
  }

  setHidden(hidden) {
    this.hidden = Boolean(hidden);
    this.redrawAll();
  }

  /** Nothing at all is drawn: hidden by the key, or opacity 0. */
  get invisible() {
    return this.hidden || this.opacity <= 0;
  }

  /** The zoom's view: CSS px offset and scale over the fitted photo. */
  setView(view) {
    this.view = { scale: view.scale, tx: view.tx, ty: view.ty };
    this.computeEdges();
    this.clearFirst = true;
    this.drawNow();
  }

  /** Take back a paint stroke (a second finger came down: the gesture is a pinch). */
  cancelPaint() {
    if (this.painting) {
      this.painting = false;
      this.lastPainted = -1;
      this.emit("strokeCancel");
    }
    if (this.rectStart >= 0) this.endRect(false);
  }

  /** Outline these cells (row-major indices): where the models are least sure. */
  setFocus(indices) {
    const old = this.focus;
    this.focus = new Set(indices);
    for (const i of old) this.invalidate(i);
    for (const i of this.focus) this.invalidate(i);
  }

  setCursor(index, visible = true) {
    const old = this.cursor;
    this.cursor = Math.max(0, Math.min(this.cells.length - 1, index));
    this.showCursor = visible;
    if (old >= 0) this.invalidate(old);
    this.invalidate(this.cursor);
    this.emit("cursor", this.cursor);
  }

  invalidate(i) {
    this.dirty.add(i);
    if (!this.frameRequested) {
      this.frameRequested = true;
      if (!this.inputStart) this.inputStart = performance.now();
      requestAnimationFrame(() => this.flush());
    }
  }

  redrawAll() {
    for (let i = 0; i < this.cells.length; i++) this.dirty.add(i);
    if (!this.frameRequested) {
      this.frameRequested = true;
      requestAnimationFrame(() => this.flush());
    }
  }

  /** Draw everything now (first paint: we do not wait a frame to become interactive). */
  drawNow() {
    for (let i = 0; i < this.cells.length; i++) this.dirty.add(i);
    this.flush(true);
  }

  flush(sync = false) {
    const t0 = performance.now();
    this.frameRequested = false;
    const dirty = this.dirty;
    this.dirty = new Set();
    if (this.clearFirst) {
      this.clearFirst = false;
      this.ctx.clearRect(0, 0, this.canvas.width, this.canvas.height);
    }
    for (const i of dirty) this.drawCell(i);
    const t1 = performance.now();
    if (!sync && this.inputStart) {
      // From the first input of this frame to the end of its repaint.
      perf.paintFrames.push(t1 - this.inputStart);
      perf.drawMs.push(t1 - t0);
      if (perf.paintFrames.length > 2000) perf.paintFrames.splice(0, 1000);
      if (perf.drawMs.length > 2000) perf.drawMs.splice(0, 1000);
    }
    this.inputStart = 0;
  }

  resize() {
    const rect = this.canvas.getBoundingClientRect();
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(rect.width * dpr));
    const hgt = Math.max(1, Math.round(rect.height * dpr));
    if (this.canvas.width !== w || this.canvas.height !== hgt) {
      this.canvas.width = w;
      this.canvas.height = hgt;
      this.hatch = null;
      this.dpr = dpr;
      this.computeEdges();
      this.drawNow();
    }
  }

  computeEdges() {
    const dpr = this.dpr || window.devicePixelRatio || 1;
    const { scale, tx, ty } = this.view;
    this.xEdges = this.edges(this.colBounds, (this.canvas.width / this.spec.width) * scale, tx * dpr);
    this.yEdges = this.edges(this.rowBounds, (this.canvas.height / this.spec.height) * scale, ty * dpr);
  }

  edges(bounds, scale, offset = 0) {
    // Integer device-pixel edges that tile exactly: no seams, no overlaps.
    const e = bounds.map(([s]) => Math.round(s * scale + offset));
    e.push(Math.round(bounds[bounds.length - 1][1] * scale + offset));
    return e;
  }

  box(i) {
    const r = Math.floor(i / this.cols);
    const c = i % this.cols;
    const x = this.xEdges[c];
    const y = this.yEdges[r];
    return [x, y, this.xEdges[c + 1] - x, this.yEdges[r + 1] - y];
  }

  hatchPattern() {
    if (this.hatch) return this.hatch;
    const size = Math.max(6, Math.round(8 * (this.dpr || 1)));
    const tile = document.createElement("canvas");
    tile.width = size;
    tile.height = size;
    const t = tile.getContext("2d");
    t.strokeStyle = "rgba(255,255,255,0.55)";
    t.lineWidth = Math.max(1, size / 6);
    t.beginPath();
    t.moveTo(0, size);
    t.lineTo(size, 0);
    t.moveTo(-size / 2, size / 2);
    t.lineTo(size / 2, -size / 2);
    t.moveTo(size / 2, size * 1.5);
    t.lineTo(size * 1.5, size / 2);
    t.stroke();
    this.hatch = this.ctx.createPattern(tile, "repeat");
    return this.hatch;
  }

  drawCell(i) {
    if (!this.xEdges) return;
    const ctx = this.ctx;
    const [x, y, w, hgt] = this.box(i);
    const cell = this.cells[i];
    const dpr = this.dpr || 1;
    ctx.clearRect(x, y, w, hgt);
    if (this.invisible) return; // opacity 0 or hidden: no fill, hatching, letters or lines
    const style = cell.label === UNCLASSIFIED ? UNCLASSIFIED_STYLE
      : cell.label !== null && cell.label !== undefined ? this.classStyles[cell.label] : null;
    const a = this.opacity;
    if (style) {
      if (cell.reviewed) {
        ctx.fillStyle = `rgba(${style.rgb}, ${a})`;
        ctx.fillRect(x, y, w, hgt);
      } else {
        ctx.fillStyle = `rgba(${style.rgb}, ${a * 0.7})`;
        ctx.fillRect(x, y, w, hgt);
        ctx.fillStyle = this.hatchPattern();
        ctx.globalAlpha = Math.min(1, a + 0.15);
        ctx.fillRect(x, y, w, hgt);
        ctx.globalAlpha = 1;
      }
    }
    // Cell border: solid for reviewed, dashed for unreviewed.
    const lw = Math.max(1, Math.round(1.5 * dpr));
    ctx.lineWidth = cell.reviewed ? lw * 1.6 : lw;
    ctx.strokeStyle = cell.reviewed ? "rgba(255,255,255,0.95)" : "rgba(255,255,255,0.6)";
    ctx.setLineDash(cell.reviewed ? [] : [4 * dpr, 3 * dpr]);
    const inset = ctx.lineWidth / 2;
    ctx.strokeRect(x + inset, y + inset, w - 2 * inset, hgt - 2 * inset);
    ctx.setLineDash([]);

    if (style) {
      // Class letter: never colour alone. A badge keeps it legible over any photo.
      // Capped: zoomed in, a cell fills the screen and its letter must not.
      const fs = Math.min(28 * dpr, Math.max(10 * dpr, Math.min(w, hgt) * 0.2));
      ctx.font = `${cell.reviewed ? 800 : 600} ${Math.round(fs)}px system-ui, "DejaVu Sans", sans-serif`;
      ctx.textAlign = "center";
      ctx.textBaseline = "middle";
      const cx = x + w / 2;
      const cy = y + hgt / 2;
      const pad = fs * 0.35;
      const tw = ctx.measureText(style.code).width;
      const bw = tw + pad * 2;
      const bh = fs * 1.35;
      ctx.fillStyle = cell.reviewed ? `rgba(${style.rgb}, 0.95)` : "rgba(20, 32, 38, 0.55)";
      roundRect(ctx, cx - bw / 2, cy - bh / 2, bw, bh, bh * 0.28);
      ctx.fill();
      if (!cell.reviewed) {
        ctx.strokeStyle = `rgba(${style.rgb}, 1)`;
        ctx.lineWidth = Math.max(1, 1.5 * dpr);
        ctx.stroke();
      }
      ctx.fillStyle = cell.reviewed ? style.ink : "#fff";
      ctx.fillText(style.code, cx, cy + fs * 0.04);
      if (cell.reviewed) {
        // A small tick in the corner marks human-reviewed cells.
        const s = Math.min(12 * dpr, Math.max(7 * dpr, Math.min(w, hgt) * 0.09));
        ctx.fillStyle = "rgba(255,255,255,0.95)";
        ctx.beginPath();
        ctx.arc(x + w - s * 1.1, y + s * 1.1, s * 0.75, 0, Math.PI * 2);
        ctx.fill();
        ctx.strokeStyle = "#1e6b3a";
        ctx.lineWidth = Math.max(1.2, s * 0.22);
        ctx.beginPath();
        ctx.moveTo(x + w - s * 1.45, y + s * 1.12);
        ctx.lineTo(x + w - s * 1.18, y + s * 1.4);
        ctx.lineTo(x + w - s * 0.75, y + s * 0.8);
        ctx.stroke();
      }
    }
    if (this.focus.has(i)) {
      // Review queue: a thick orange outline with a dark edge reads over any photo.
      const fw = Math.max(3, Math.round(3.5 * dpr));
      const o = fw / 2 + Math.max(1, dpr);
      ctx.setLineDash([]);
      ctx.lineWidth = fw + 2 * dpr;
      ctx.strokeStyle = "rgba(20, 20, 20, 0.65)";
      ctx.strokeRect(x + o, y + o, w - 2 * o, hgt - 2 * o);
      ctx.lineWidth = fw;
      ctx.strokeStyle = "#ff9f1c";
      ctx.strokeRect(x + o, y + o, w - 2 * o, hgt - 2 * o);
    }
    if (this.preview.has(i)) {
      // The rectangle being dragged out: the class it will get, outlined.
      const ps = this.previewLabel === UNCLASSIFIED ? UNCLASSIFIED_STYLE : this.classStyles[this.previewLabel];
      if (ps) {
        ctx.fillStyle = `rgba(${ps.rgb}, 0.45)`;
        ctx.fillRect(x, y, w, hgt);
      }
      ctx.setLineDash([6 * dpr, 4 * dpr]);
      ctx.lineWidth = Math.max(2, 2.5 * dpr);
      ctx.strokeStyle = "#ffffff";
      ctx.strokeRect(x + 1.5 * dpr, y + 1.5 * dpr, w - 3 * dpr, hgt - 3 * dpr);
      ctx.setLineDash([]);
    }
    if (i === this.hover || (this.showCursor && i === this.cursor)) {
      ctx.lineWidth = Math.max(2, 3 * dpr);
      ctx.strokeStyle = i === this.cursor && this.showCursor ? "#1b72e8" : "rgba(255, 236, 120, 0.95)";
      const inset2 = ctx.lineWidth / 2;
      ctx.strokeRect(x + inset2, y + inset2, w - 2 * inset2, hgt - 2 * inset2);
    }
  }

  cellAt(clientX, clientY) {
    const rect = this.canvas.getBoundingClientRect();
    const { scale, tx, ty } = this.view;
    // Undo the view: the fraction of the photo under the pointer.
    const fx = (clientX - rect.left - tx) / (rect.width * scale);
    const fy = (clientY - rect.top - ty) / (rect.height * scale);
    if (fx < 0 || fy < 0 || fx >= 1 || fy >= 1) return -1;
    const px = fx * this.spec.width;
    const py = fy * this.spec.height;
    const col = findBound(this.colBounds, px);
    const row = findBound(this.rowBounds, py);
    return this.index(row, col);
  }

  setHover(i) {
    if (i === this.hover) return;
    const old = this.hover;
    this.hover = i;
    if (old >= 0) this.invalidate(old);
    if (i >= 0) this.invalidate(i);
  }

  bindPointer() {
    const cv = this.canvas;
    cv.addEventListener("pointerdown", (e) => {
      if (e.button !== 0 || this.panMode || e.altKey) return; // the zoom pans these
      if (!e.isPrimary) return; // a second finger: a pinch, which the zoom takes
      this.inputStart = this.inputStart || performance.now();
      const i = this.cellAt(e.clientX, e.clientY);
      if (i < 0) return;
      cv.setPointerCapture?.(e.pointerId);
      if (e.shiftKey || this.rectMode) {
        // Shift+drag (or the Fill rectangle mode): a rectangle, filled on release.
        this.rectStart = i;
        this.setPreview(i, i);
        e.preventDefault();
        return;
      }
      this.painting = true;
      this.lastPainted = i;
      this.emit("paint", Math.floor(i / this.cols), i % this.cols, true);
      e.preventDefault();
    });
    cv.addEventListener("pointermove", (e) => {
      if (!this.inputStart) this.inputStart = performance.now();
      const i = this.cellAt(e.clientX, e.clientY);
      this.setHover(i);
      this.emit("hover", i, e);
      if (this.rectStart >= 0 && i >= 0) this.setPreview(this.rectStart, i);
      if (this.painting && i >= 0 && i !== this.lastPainted) {
        // Fill every cell the pointer crossed since the last event (fast drags skip cells).
        for (const j of this.cellsBetween(this.lastPainted, i)) {
          this.emit("paint", Math.floor(j / this.cols), j % this.cols, false);
        }
        this.lastPainted = i;
      }
    });
    const end = () => {
      if (this.rectStart >= 0) this.endRect(true);
      if (this.painting) {
        this.painting = false;
        this.lastPainted = -1;
        this.emit("strokeEnd");
      }
    };
    cv.addEventListener("pointerup", end);
    cv.addEventListener("pointercancel", end);
    cv.addEventListener("pointerleave", (e) => {
      this.setHover(-1);
      this.emit("hover", -1, e);
    });
  }

  /** Show the rectangle spanned by cells a and b as the preview. */
  setPreview(a, b) {
    const old = this.preview;
    this.preview = new Set(this.cellsInRect(a, b));
    for (const i of old) if (!this.preview.has(i)) this.invalidate(i);
    for (const i of this.preview) if (!old.has(i)) this.invalidate(i);
    this.previewEnd = b;
  }

  endRect(apply) {
    const start = this.rectStart;
    const stop = this.previewEnd ?? start;
    this.rectStart = -1;
    const old = this.preview;
    this.preview = new Set();
    for (const i of old) this.invalidate(i);
    if (apply && start >= 0) this.emit("rect", this.cellsInRect(start, stop));
  }

  /** Row-major indices of the cells in the rectangle with corners a and b. */
  cellsInRect(a, b) {
    const [r0, r1] = [Math.floor(a / this.cols), Math.floor(b / this.cols)].sort((p, q) => p - q);
    const [c0, c1] = [a % this.cols, b % this.cols].sort((p, q) => p - q);
    const out = [];
    for (let r = r0; r <= r1; r++) for (let c = c0; c <= c1; c++) out.push(this.index(r, c));
    return out;
  }

  cellsBetween(from, to) {
    const r0 = Math.floor(from / this.cols);
    const c0 = from % this.cols;
    const r1 = Math.floor(to / this.cols);
    const c1 = to % this.cols;
    const steps = Math.max(Math.abs(r1 - r0), Math.abs(c1 - c0));
    const out = [];
    for (let s = 1; s <= steps; s++) {
      const r = Math.round(r0 + ((r1 - r0) * s) / steps);
      const c = Math.round(c0 + ((c1 - c0) * s) / steps);
      const j = this.index(r, c);
      if (out[out.length - 1] !== j) out.push(j);
    }
    return out;
  }
}

function findBound(bounds, v) {
  // Binary search: grids are small, but this stays O(log n) for any grid.
  let lo = 0;
  let hi = bounds.length - 1;
  while (lo < hi) {
    const mid = (lo + hi) >> 1;
    if (v >= bounds[mid][1]) lo = mid + 1;
    else hi = mid;
  }
  return lo;
}

function roundRect(ctx, x, y, w, h, r) {
  ctx.beginPath();
  ctx.moveTo(x + r, y);
  ctx.arcTo(x + w, y, x + w, y + h, r);
  ctx.arcTo(x + w, y + h, x, y + h, r);
  ctx.arcTo(x, y + h, x, y, r);
  ctx.arcTo(x, y, x + w, y, r);
  ctx.closePath();
}
