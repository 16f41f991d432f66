// Zoom and pan over the review photo. The photo layer (the display-size copy and a crop
// of the original) moves by one CSS transform; the grid canvas draws with the same view,
// so cells stay on the pixels they were predicted from. Past the display copy's detail,
// a region of the original is fetched at the screen's resolution (never above the
// original's own), once the view rests.

import { BASE } from "./api.js";
import { perf } from "./grid-overlay.js";

// Most CSS px one photo pixel may take when zoomed in (enough to see single blades).
const MAX_PX_PER_PIXEL = 4;
const REGION_DELAY_MS = 120;

export class ZoomView {
  /**
   * @param {{stage: HTMLElement, layer: HTMLElement, overlay: any, imageId: number,
   *          width: number, height: number, onChange?: (view: any) => void}} opts
   */
  constructor({ stage, layer, overlay, imageId, width, height, onChange }) {
    this.stage = stage;
    this.layer = layer;
    this.overlay = overlay;
    this.imageId = imageId;
    this.width = width; // the photo's pixels (after EXIF rotation): the grid's frame
    this.height = height;
    this.onChange = onChange || (() => {});
    this.view = { scale: 1, tx: 0, ty: 0 };
    this.pointers = new Map();
    this.drag = null;
    this.pinch = null;
    this.regionTimer = 0;
    this.regionSeq = 0;
    this.region = document.createElement("img");
    this.region.className = "region";
    this.region.alt = "";
    this.region.hidden = true;
    this.region.decoding = "async";
    layer.append(this.region);
    this.bind();
  }

  /** CSS px per photo pixel at the fitted size. */
  get fitted() {
    return this.stage.clientWidth / this.width;
  }

  get maxScale() {
    return Math.max(1, MAX_PX_PER_PIXEL / this.fitted);
  }

  /** Zoom by `factor` keeping the stage point (px, py) (CSS px) in place. */
  zoomAt(factor, px, py) {
    const { scale, tx, ty } = this.view;
    const next = Math.min(this.maxScale, Math.max(1, scale * factor));
    const k = next / scale;
    this.set({ scale: next, tx: px - (px - tx) * k, ty: py - (py - ty) * k });
  }

  zoomBy(factor) {
    this.zoomAt(factor, this.stage.clientWidth / 2, this.stage.clientHeight / 2);
  }

  /** Zoom until one photo pixel is one device pixel (the original's own detail). */
  zoomToNative() {
    const dpr = window.devicePixelRatio || 1;
    this.zoomBy(1 / (this.fitted * dpr) / this.view.scale);
  }

  fit() {
    this.set({ scale: 1, tx: 0, ty: 0 });
  }

  panBy(dx, dy) {
    this.set({ ...this.view, tx: this.view.tx + dx, ty: this.view.ty + dy });
  }

  /** Apply a view, kept inside the photo (no empty margins when zoomed). */
  set(view) {
    const sw = this.stage.clientWidth;
    const sh = this.stage.clientHeight;
    const scale = Math.min(this.maxScale, Math.max(1, view.scale));
    const tx = Math.min(0, Math.max(sw - sw * scale, view.tx));
    const ty = Math.min(0, Math.max(sh - sh * scale, view.ty));
    this.view = { scale, tx, ty };
    this.layer.style.transform = `translate(${tx}px, ${ty}px) scale(${scale})`;
    this.overlay.setView(this.view);
    this.stage.classList.toggle("zoomed", scale > 1.0001);
    this.onChange(this.view);
    clearTimeout(this.regionTimer);
    this.regionTimer = setTimeout(() => this.fetchRegion(), REGION_DELAY_MS);
  }

  /** The stage was resized: keep the zoom, re-clamp the offset. */
  refresh() {
    this.set(this.view);
  }

  /** The visible box of the photo in its own pixels, and the width to fetch it at. */
  visibleRegion() {
    const sw = this.stage.clientWidth;
    const sh = this.stage.clientHeight;
    const { scale, tx, ty } = this.view;
    const perPixel = this.fitted * scale; // CSS px per photo pixel
    const x = Math.max(0, Math.floor(-tx / perPixel));
    const y = Math.max(0, Math.floor(-ty / perPixel));
    const x1 = Math.min(this.width, Math.ceil((sw - tx) / perPixel));
    const y1 = Math.min(this.height, Math.ceil((sh - ty) / perPixel));
    const w = Math.max(1, x1 - x);
    const h = Math.max(1, y1 - y);
    const dpr = window.devicePixelRatio || 1;
    const width = Math.max(1, Math.min(w, Math.ceil(w * perPixel * dpr)));
    return { x, y, w, h, width };
  }

  fetchRegion() {
    if (this.view.scale <= 1.0001) {
      this.region.hidden = true; // fitted: the display copy has all the screen can show
      return;
    }
    const r = this.visibleRegion();
    const seq = ++this.regionSeq;
    perf.regionWanted = r; // the browser tests wait for this crop to be the one shown
    const url = `${BASE}/images/${this.imageId}/region?x=${r.x}&y=${r.y}&w=${r.w}&h=${r.h}&width=${r.width}`;
    const next = new Image();
    next.decoding = "async";
    next.onload = () => {
      if (seq !== this.regionSeq || this.view.scale <= 1.0001) return;
      // Place the crop in the layer's fitted coordinates; the layer's transform zooms it.
      const k = this.fitted;
      Object.assign(this.region.style, {
        left: `${r.x * k}px`, top: `${r.y * k}px`, width: `${r.w * k}px`, height: `${r.h * k}px`,
      });
      this.region.src = next.src;
      Object.assign(this.region.dataset, { x: r.x, y: r.y, w: r.w, h: r.h, width: r.width });
      this.region.hidden = false;
      perf.regions ??= [];
      perf.regions.push({ ...r, naturalWidth: next.naturalWidth, naturalHeight: next.naturalHeight });
    };
    next.src = url;
  }

  bind() {
    const stage = this.stage;
    stage.addEventListener("wheel", (e) => {
      e.preventDefault();
      const rect = stage.getBoundingClientRect();
      // Pinch on a trackpad arrives as ctrl+wheel with small deltas: the same zoom.
      const factor = Math.exp(-e.deltaY * (e.ctrlKey ? 0.01 : 0.002));
      this.zoomAt(factor, e.clientX - rect.left, e.clientY - rect.top);
    }, { passive: false });
    stage.addEventListener("contextmenu", (e) => e.preventDefault());
    stage.addEventListener("pointerdown", (e) => {
      this.pointers.set(e.pointerId, { x: e.clientX, y: e.clientY });
      if (this.pointers.size === 2) {
        // Two fingers: pinch zoom and pan; the paint stroke the first finger began ends.
        this.overlay.cancelPaint();
        this.pinch = this.pinchState();
        this.drag = null;
        return;
      }
      const pans = e.button === 1 || e.button === 2 || this.overlay.panMode || e.altKey;
      if (pans && this.pointers.size === 1) {
        this.drag = { x: e.clientX, y: e.clientY };
        stage.setPointerCapture?.(e.pointerId);
        stage.classList.add("panning");
        e.preventDefault();
      }
    });
    stage.addEventListener("pointermove", (e) => {
      if (!this.pointers.has(e.pointerId)) return;
      this.pointers.set(e.pointerId, { x: e.clientX, y: e.clientY });
      if (this.pinch && this.pointers.size === 2) {
        const now = this.pinchState();
        const rect = stage.getBoundingClientRect();
        this.panBy(now.cx - this.pinch.cx, now.cy - this.pinch.cy);
        this.zoomAt(now.d / this.pinch.d, now.cx - rect.left, now.cy - rect.top);
        this.pinch = now;
      } else if (this.drag) {
        this.panBy(e.clientX - this.drag.x, e.clientY - this.drag.y);
        this.drag = { x: e.clientX, y: e.clientY };
      }
    });
    const up = (e) => {
      this.pointers.delete(e.pointerId);
      if (this.pointers.size < 2) this.pinch = null;
      if (!this.pointers.size) {
        this.drag = null;
        stage.classList.remove("panning");
      }
    };
    stage.addEventListener("pointerup", up);
    stage.addEventListener("pointercancel", up);
  }

  pinchState() {
    const [a, b] = [...this.pointers.values()];
    return { cx: (a.x + b.x) / 2, cy: (a.y + b.y) / 2, d: Math.max(1, Math.hypot(a.x - b.x, a.y - b.y)) };
  }

  destroy() {
    clearTimeout(this.regionTimer);
    this.regionSeq += 1;
  }
}
