// Review: the photo with its grid overlay; zoom into the original, paint cells (freehand
// or Shift+drag rectangles), accept model labels, undo/redo, save without a reload, and
// merge when another reviewer (or another tab of yours) saved first (409).

import { api, ApiError } from "./api.js";
import { h, clear, toast, dialog, fmtPct, isTyping } from "./ui.js";
import { GridOverlay, UNCLASSIFIED, mark, perf } from "./grid-overlay.js";
import { ZoomView } from "./zoom.js";
import { nearChance, imageUrl, loadImageOrder, neighbours, predictionLayers, modelKinds, kindTitle, reviewQueue, saveQueueOrder, savedQueueOrder } from "./data.js";
import { navigate } from "./state.js";

/**
 * The label sources a reviewer switches between: the human labels, then every model kind
 * that writes predictions (encoders predict nothing), in the registry's order and with
 * its names; a layer of a kind the registry did not answer for comes last, by its name.
 */
function labelSources(kinds, layers) {
  const sources = [["human", "Human"]];
  for (const kind of Object.values(kinds)) if (kind.artefact !== "encoder") sources.push([kind.name, kind.title]);
  for (const key of Object.keys(layers)) {
    if (key !== "serving" && !sources.some(([k]) => k === key)) sources.push([key, key]);
  }
  return sources;
}

/** Called by the router as soon as a review route is entered: the timing starts here. */
export function markOpen() {
  mark("review:open");
  delete perf.marks["review:interactive"];
  delete perf.marks["review:photo"];
}

export async function render(root, ctx) {
  const project = ctx.project;
  const classes = project.classList;
  const me = ctx.me;
  const imageId = ctx.params.imageId;
  if (!imageId) {
    // The default order: the review queue (most useful images first), then the rest.
    const [queue, gallery] = await Promise.all([reviewQueue(project.id).catch(() => null), loadImageOrder(project.id)]);
    const order = queueOrder(project.id, queue, gallery);
    if (!order.length) {
      root.append(h("div", { class: "empty", style: { maxWidth: "720px", margin: "40px auto" } },
        h("h2", {}, "Nothing to review yet"), h("p", {}, "Upload survey photos first."),
        h("a", { class: "btn primary", href: `#/p/${project.id}/upload` }, "Upload")));
      return;
    }
    navigate(`/p/${project.id}/review/${order[0]}`, { replace: true });
    return;
  }

  // Start the photo and every read at once; the overlay needs only the metadata.
  // The queue is not needed to become interactive: it is awaited after the first paint.
  const queuePromise = reviewQueue(project.id).catch(() => null);
  const photo = new Image();
  photo.decoding = "async";
  photo.alt = "";
  photo.src = imageUrl(imageId, "display");
  const [detail, layers, kinds] = await Promise.all([
    api.get(`/images/${imageId}`),
    predictionLayers(project.id, imageId).catch(() => ({})),
    modelKinds().catch(() => ({})),
  ]);
  if (!ctx.isCurrent()) return;
  const sources = labelSources(kinds, layers);

  const rows = detail.grid_rows ?? project.rows;
  const cols = detail.grid_cols ?? project.cols;
  const n = rows * cols;
  const state = {
    version: detail.labels_version ?? 0,
    base: new Array(n).fill(null), // server's reviewed labels
    edits: new Array(n).fill(null), // working reviewed labels
    source: layers.ensemble ? "ensemble" : layers.seafeats ? "seafeats" : layers.seaclip ? "seaclip" : "human",
    current: 0,
    undo: [],
    redo: [],
    stroke: null,
    saving: false,
    threshold: 0.8,
  };
  for (const c of detail.cells || []) {
    state.base[c.row * cols + c.col] = c.label;
    state.edits[c.row * cols + c.col] = c.label;
  }
  // Painting defaults to the image's own tag: usually the class the reviewer wants.
  if (detail.label !== null && detail.label !== undefined) state.current = detail.label;

  // ---------- layout
  const stage = h("div", { class: "stage", id: "stage" });
  const canvas = h("canvas", {
    id: "grid-canvas",
    tabindex: "0",
    role: "application",
    "aria-roledescription": "patch grid",
    "aria-label": `Patch grid, ${rows} rows by ${cols} columns. Arrow keys move, Space paints the selected class, keys 1 to ${Math.min(9, classes.length)} pick a class.`,
  });
  const hover = h("div", { class: "hovercard", hidden: true, id: "hovercard" });
  const loading = h("div", { class: "loading" }, "Loading photo…");
  // The photo layer moves with the zoom; the canvas draws the grid with the same view.
  const layer = h("div", { class: "zoom-layer", id: "zoom-layer" }, photo);
  stage.append(layer, canvas, hover, loading);
  const zoomOut = h("button", { class: "btn small", type: "button", id: "zoom-out", "aria-label": "Zoom out (minus key)", onclick: () => zoom.zoomBy(1 / 1.6) }, "−");
  const zoomIn = h("button", { class: "btn small", type: "button", id: "zoom-in", "aria-label": "Zoom in (plus key)", onclick: () => zoom.zoomBy(1.6) }, "+");
  const zoomFit = h("button", { class: "btn small", type: "button", id: "zoom-fit", onclick: () => zoom.fit() }, "Fit ", h("kbd", {}, "0"));
  const zoomNative = h("button", { class: "btn small", type: "button", id: "zoom-native", title: "One photo pixel per screen pixel: the original's full detail", onclick: () => zoom.zoomToNative() }, "Full detail");
  const zoomLevel = h("span", { class: "small num zoom-level", id: "zoom-level", "aria-live": "polite" }, "Fitted");
  const panBtn = h("button", { class: "btn small", type: "button", id: "pan-mode", "aria-pressed": "false", onclick: () => setPanMode(!overlay.panMode) }, "Pan ", h("kbd", {}, "M"));
  const hideBtn = h("button", { class: "btn small", type: "button", id: "toggle-overlay", "aria-pressed": "false", onclick: () => setOverlayHidden(!overlay.hidden) }, "Hide grid ", h("kbd", {}, "H"));
  const stageTools = h("div", { class: "stage-tools", role: "toolbar", "aria-label": "Zoom and view" },
    zoomOut, zoomIn, zoomFit, zoomNative, zoomLevel, h("span", { class: "spacer" }), panBtn, hideBtn);
  const stageWrap = h("div", { class: "stage-wrap" }, stageTools, stage,
    h("p", { class: "small stage-hint" }, "Wheel or pinch to zoom; drag with the right button, Alt or Pan to move."));
  const announce = h("div", { class: "sr-only", "aria-live": "polite", id: "cell-announce" });

  const saveState = h("span", { class: "save-state saved", id: "save-state", role: "status" }, "Saved");
  const reloadBtn = h("button", { class: "btn small", type: "button", id: "load-latest", hidden: true, onclick: () => loadLatest() }, "Load latest");
  const saveBtn = h("button", { class: "btn primary", type: "button", id: "save", onclick: () => save() }, "Save ", h("kbd", {}, "Ctrl S"));
  const undoBtn = h("button", { class: "btn small", type: "button", id: "undo", onclick: () => undo(), "aria-label": "Undo (Ctrl+Z)" }, "Undo");
  const redoBtn = h("button", { class: "btn small", type: "button", id: "redo", onclick: () => redo(), "aria-label": "Redo (Ctrl+Shift+Z)" }, "Redo");
  const prevBtn = h("button", { class: "btn small", type: "button", id: "prev", onclick: () => go(-1), "aria-label": "Previous image (P)" }, "← Prev");
  const nextBtn = h("button", { class: "btn small", type: "button", id: "next", onclick: () => go(1), "aria-label": "Next image (N)" }, "Next →");
  const position = h("span", { class: "muted small num", id: "position" });
  // The image tag, changeable here: the reasons below may say the cells contradict it.
  const tagDot = h("span", { class: "dot" });
  const tagSelect = h("select", { id: "image-tag", "aria-label": "Image tag" },
    h("option", { value: "" }, "not tagged"),
    ...classes.map((c, i) => h("option", { value: String(i) }, c.name)));
  tagSelect.value = detail.label ?? "";
  const tagChip = h("label", { class: "chip tag-chip", for: "image-tag" }, tagDot, "Image tag: ", tagSelect);
  const showTag = () => { tagDot.style.background = detail.label != null ? classes[detail.label]?.colour : "transparent"; };
  showTag();
  tagSelect.addEventListener("change", () => setTag(tagSelect.value === "" ? null : Number(tagSelect.value)));

  const reasonsEl = h("div", { class: "queue-reasons", id: "queue-reasons", "aria-live": "polite" });
  const toolbar = h("div", { class: "review-toolbar" },
    prevBtn, nextBtn, position,
    h("span", { class: "title", title: detail.original_filename }, detail.original_filename),
    tagChip,
    detail.site ? h("span", { class: "chip" }, `Site: ${detail.site}`) : null,
    h("span", { class: "spacer" }), undoBtn, redoBtn, saveState, reloadBtn, saveBtn);

  // Source switch
  const sourceSwitch = h("div", { class: "segmented full", role: "radiogroup", "aria-label": "Labels shown" });
  for (const [key, label] of sources) {
    const available = key === "human" || layers[key];
    sourceSwitch.append(h("button", {
      type: "button", role: "radio", "data-source": key, disabled: !available,
      title: available ? (layers[key]?.name || "") : `No ${label} prediction for this image yet`,
      "aria-checked": String(state.source === key), onclick: () => setSource(key),
    }, label));
  }
  // Which versions these predictions come from (the server's serving rule).
  const servingNote = h("p", { class: "small muted", id: "review-serving" },
    layers.serving ? `Serving: ${layers.serving.label}` : "");
  // The version whose cells are on screen, by name (the overlay's source).
  const shownVersion = h("p", { class: "small shown-version", id: "shown-version", "aria-live": "polite" });
  const chanceWarning = h("p", { class: "notice small chance-warning", id: "chance-warning", role: "note", hidden: true });
  sourceSwitch.addEventListener("keydown", (e) => {
    if (e.key !== "ArrowRight" && e.key !== "ArrowLeft") return;
    const keys = sources.map(([k]) => k).filter((k) => k === "human" || layers[k]);
    const i = keys.indexOf(state.source);
    const next = keys[(i + (e.key === "ArrowRight" ? 1 : keys.length - 1)) % keys.length];
    setSource(next);
    sourceSwitch.querySelector(`[data-source="${next}"]`).focus();
    e.preventDefault();
  });

  // Class picker
  const counts = new Array(classes.length).fill(0);
  const countEls = [];
  const picker = h("div", { class: "class-picker", role: "radiogroup", "aria-label": "Paint class" });
  classes.forEach((c, i) => {
    const count = h("span", { class: "count" });
    countEls.push(count);
    picker.append(h("button", {
      type: "button", class: "class-btn", "data-class": String(i), role: "radio",
      "aria-checked": String(i === state.current),
      onclick: () => pick(i),
    },
    h("kbd", {}, i < 9 ? String(i + 1) : ""),
    h("span", { class: "sw", style: { background: c.colour } }, c.code),
    h("span", {}, c.name), count));
  });
  // A project may allow "Unclassified" for cells a fish or the frame hides.
  const unclassifiedCount = h("span", { class: "count" });
  if (project.unclassified_cells) {
    picker.append(h("button", {
      type: "button", class: "class-btn", "data-class": String(UNCLASSIFIED), role: "radio", id: "pick-unclassified",
      "aria-checked": "false", title: "Hidden by a fish, the frame or murk: left out of training, metrics and cover",
      onclick: () => pick(UNCLASSIFIED),
    }, h("kbd", {}, "U"), h("span", { class: "sw unclassified" }, "?"), h("span", {}, "Unclassified"), unclassifiedCount));
  }
  const fillBtn = h("button", { class: "btn small", type: "button", id: "fill-unreviewed", onclick: () => fillUnreviewed() });

  const opacity = h("input", { type: "range", id: "opacity", min: "0", max: "100", value: "45", style: { width: "100%" } });
  opacity.addEventListener("input", () => overlay.setOpacity(Number(opacity.value) / 100));
  const threshold = h("input", { type: "range", id: "threshold", min: "50", max: "99", value: String(state.threshold * 100), style: { flex: 1 } });
  const thresholdOut = h("output", { for: "threshold", class: "num small", id: "threshold-out" }, fmtPct(state.threshold));
  threshold.addEventListener("input", () => {
    state.threshold = Number(threshold.value) / 100;
    thresholdOut.textContent = fmtPct(state.threshold);
    acceptAboveBtn.textContent = `Accept cells ≥ ${fmtPct(state.threshold)}`;
  });
  const acceptAllBtn = h("button", { class: "btn small", type: "button", id: "accept-all", onclick: () => accept(0) }, "Accept all");
  const acceptAboveBtn = h("button", { class: "btn small", type: "button", id: "accept-above", onclick: () => accept(state.threshold) }, `Accept cells ≥ ${fmtPct(state.threshold)}`);
  const clearBtn = h("button", { class: "btn small ghost danger", type: "button", id: "clear-review", onclick: clearAll }, "Clear my review");
  const progress = h("div", { class: "small muted num", id: "review-progress" });

  const side = h("aside", { class: "review-side", "aria-label": "Review tools" },
    h("section", { class: "card" }, h("h3", {}, "Show"), sourceSwitch, servingNote,
      shownVersion, chanceWarning,
      h("div", { class: "field", style: { marginTop: "12px", marginBottom: 0 } },
        h("label", { for: "opacity" }, "Overlay opacity (0: nothing drawn)"), opacity)),
    h("section", { class: "card" }, h("h3", {}, "Paint class"), picker,
      h("p", { class: "small muted", style: { marginTop: "8px", marginBottom: "8px" } }, "Click or drag across cells to paint; Shift+drag fills a rectangle."),
      fillBtn),
    h("section", { class: "card" }, h("h3", {}, "Accept model labels"),
      h("div", { class: "row", style: { gap: "8px" } }, h("label", { for: "threshold", class: "small" }, "Confidence"), threshold, thresholdOut),
      h("div", { class: "row", style: { gap: "8px", marginTop: "8px" } }, acceptAboveBtn, acceptAllBtn),
      h("div", { style: { marginTop: "10px" } }, progress),
      h("div", { class: "row", style: { marginTop: "8px" } }, clearBtn)),
    h("section", { class: "card" }, h("h3", {}, "Legend"),
      h("div", { class: "legend-row" }, h("span", { class: "sq reviewed" }), "Reviewed by a person (solid, ✓)"),
      h("div", { class: "legend-row", style: { marginTop: "6px" } }, h("span", { class: "sq unreviewed" }), "Model suggestion, not reviewed (hatched)"),
      h("div", { class: "legend-row", style: { marginTop: "6px" } }, h("span", { class: "sq focus" }), "Least sure: look here first (review queue)"),
      h("hr"),
      h("div", { class: "shortcuts" },
        h("kbd", {}, `1–${Math.min(9, classes.length)}`), "pick class",
        h("kbd", {}, "Space"), "paint focused cell",
        h("kbd", {}, "Shift drag"), "fill a rectangle",
        h("kbd", {}, "H"), "hide / show the grid",
        h("kbd", {}, "+ / − / 0"), "zoom in / out / fit",
        h("kbd", {}, "M"), "drag pans instead of painting",
        h("kbd", {}, "Arrows"), "move in grid",
        h("kbd", {}, "N / P"), "next / previous image",
        h("kbd", {}, "A"), "accept above confidence",
        h("kbd", {}, "V"), "next label source",
        h("kbd", {}, "Ctrl Z"), "undo (Shift: redo)",
        h("kbd", {}, "Ctrl S"), "save")),
  );
  root.append(toolbar, reasonsEl, h("div", { class: "review-layout" }, h("div", {}, stageWrap, announce), side));

  // ---------- overlay
  const overlay = new GridOverlay(canvas, { width: detail.width, height: detail.height, rows, cols, classes });
  const zoom = new ZoomView({
    stage, layer, overlay, imageId, width: detail.width, height: detail.height,
    onChange: (v) => {
      const dpr = window.devicePixelRatio || 1;
      const perPixel = (stage.clientWidth / detail.width) * v.scale * dpr;
      zoomLevel.textContent = v.scale <= 1.0001 ? "Fitted" : `${Math.round(perPixel * 100)}% of full detail`;
      zoomOut.disabled = zoomFit.disabled = v.scale <= 1.0001;
      zoomIn.disabled = v.scale >= zoom.maxScale - 1e-6;
    },
  });
  const fit = () => {
    const avail = stageWrap.clientWidth - 20;
    const maxH = Math.max(240, window.innerHeight - stageWrap.getBoundingClientRect().top - 36);
    const ratio = detail.width / detail.height;
    const w = Math.min(avail, maxH * ratio);
    stage.style.width = `${Math.floor(w)}px`;
    stage.style.height = `${Math.floor(w / ratio)}px`;
    zoom?.refresh();
  };
  fit();
  const ro = new ResizeObserver(fit);
  ro.observe(stageWrap);
  window.addEventListener("resize", fit);

  const display = (i) => {
    const reviewed = state.edits[i];
    const layer = layers[state.source];
    const conf = layer ? layer.conf[i] : null;
    if (reviewed !== null) return { label: reviewed, reviewed: true, conf };
    if (layer) return { label: layer.labels[i], reviewed: false, conf };
    return { label: null, reviewed: false, conf: null };
  };
  overlay.setCells(Array.from({ length: n }, (_, i) => display(i)));
  overlay.drawNow();
  overlay.setOpacity(0.45);
  zoom.refresh();
  showShownVersion();
  refreshFill();
  refreshCounts();
  refreshButtons();
  mark("review:interactive");
  canvas.dataset.image = String(imageId);
  canvas.dataset.ready = "1";
  const onPhoto = () => {
    mark("review:photo");
    loading.remove();
  };
  if (photo.complete && photo.naturalWidth) onPhoto();
  else {
    photo.addEventListener("load", onPhoto, { once: true });
    photo.addEventListener("error", () => { loading.textContent = "The photo could not be loaded."; }, { once: true });
  }

  overlay.on("paint", (row, col, first) => {
    if (first) state.stroke = [];
    paintCell(row * cols + col, state.current);
  });
  overlay.on("strokeEnd", () => endStroke());
  overlay.on("strokeCancel", () => cancelStroke());
  overlay.on("rect", (cells) => {
    applyBatch(cells.map((i) => [i, state.current]));
    toast(`Filled ${cells.length} cell${cells.length === 1 ? "" : "s"} with ${labelName(state.current)}`);
  });
  overlay.previewLabel = state.current;
  let lastHover = null;
  overlay.on("hover", (i, e) => {
    lastHover = e;
    showHover(i, e);
  });
  overlay.on("cursor", (i) => describe(i));

  // Neighbours for next/previous (the queue first, then the gallery's order); also
  // preloads the next photo. A remembered order keeps next/previous stable while
  // reviewed images drop out of the server's ranking.
  const queue = await queuePromise;
  const item = queue?.items?.find((it) => it.image_id === imageId) || null;
  showReasons(item, queue);
  let saved = savedQueueOrder(project.id);
  let order = saved.ids;
  if (!order.includes(imageId)) {
    let gallery = await loadImageOrder(project.id);
    // A remembered order from an older gallery view may not hold this image: refresh it.
    if (!gallery.includes(imageId)) gallery = await loadImageOrder(project.id, { fresh: true });
    order = queueOrder(project.id, queue, gallery);
    saved = savedQueueOrder(project.id);
  }
  const nb = neighbours(order, imageId);
  const queued = nb.index >= 0 && nb.index < saved.queued;
  position.textContent = nb.index < 0 ? "" : queued ? `Queue ${nb.index + 1} / ${saved.queued}` : `${nb.index + 1} / ${order.length}`;
  position.title = queued ? "Position in the review queue: images the models are least sure about come first" : "";
  prevBtn.disabled = !nb.prev;
  nextBtn.disabled = !nb.next;
  if (nb.next) new Image().src = imageUrl(nb.next, "display");

  function showReasons(it, q) {
    clear(reasonsEl);
    if (!q) return;
    if (!it) {
      if (q.items?.length) reasonsEl.append(h("span", { class: "small muted" }, "Not in the review queue: no unreviewed cell with a prediction."));
      return;
    }
    const text = {
      contradicts_label: () => "contradicts its label",
      models_disagree: () => `models disagree on ${it.disagreements} cell${it.disagreements === 1 ? "" : "s"}`,
      uncertain: () => "uncertain",
    };
    reasonsEl.append(h("span", { class: "small muted" }, "Why review this image:"));
    for (const r of it.reasons || []) {
      reasonsEl.append(h("span", { class: `chip reason ${r.code}`, "data-reason": r.code, title: r.detail },
        (text[r.code] || (() => r.code.replace(/_/g, " ")))()));
    }
    if (!it.reasons?.length) reasonsEl.append(h("span", { class: "chip reason" }, "ranked by uncertainty"));
    const major = majorityLabel();
    if ((it.reasons || []).some((r) => r.code === "contradicts_label") && major !== null && major !== detail.label) {
      // The fix is often the tag, not the cells: offer it where the contradiction is said.
      reasonsEl.append(h("button", { class: "btn small", type: "button", id: "retag-majority",
        onclick: () => { tagSelect.value = String(major); setTag(major); } }, `Tag as ${classes[major].name}`));
    }
    const spots = (it.cells || []).filter((c) => c.row < rows && c.col < cols);
    overlay.setFocus(spots.map((c) => c.row * cols + c.col));
    if (spots.length) {
      reasonsEl.append(h("span", { class: "small muted", id: "queue-cells" },
        `Outlined in orange: the ${spots.length} cell${spots.length === 1 ? "" : "s"} the models are least sure about`,
        ` (${spots.map((c) => `R${c.row + 1} C${c.col + 1}`).join(", ")}).`));
    }
  }

  // ---------- editing
  function paintCell(i, label, record = true) {
    const before = state.edits[i];
    if (before === label) return;
    state.edits[i] = label;
    if (record && state.stroke) state.stroke.push([i, before, label]);
    overlay.setCell(Math.floor(i / cols), i % cols, display(i));
    if (i === overlay.hover && lastHover) showHover(i, lastHover);
  }
  function endStroke() {
    if (state.stroke?.length) {
      state.undo.push(state.stroke);
      state.redo = [];
    }
    state.stroke = null;
    refreshCounts();
    refreshButtons();
  }
  // The first finger of a pinch painted before the second came down: undo it unseen.
  function cancelStroke() {
    const stroke = state.stroke || [];
    for (let k = stroke.length - 1; k >= 0; k--) paintCell(stroke[k][0], stroke[k][1], false);
    state.stroke = null;
    refreshCounts();
    refreshButtons();
  }
  function applyBatch(changes) {
    state.stroke = [];
    for (const [i, label] of changes) paintCell(i, label);
    endStroke();
  }
  function undo() {
    const stroke = state.undo.pop();
    if (!stroke) return;
    for (let k = stroke.length - 1; k >= 0; k--) paintCell(stroke[k][0], stroke[k][1], false);
    state.redo.push(stroke);
    refreshCounts();
    refreshButtons();
  }
  function redo() {
    const stroke = state.redo.pop();
    if (!stroke) return;
    for (const [i, , after] of stroke) paintCell(i, after, false);
    state.undo.push(stroke);
    refreshCounts();
    refreshButtons();
  }
  function accept(min) {
    const layer = layers[state.source];
    if (!layer) {
      toast("Choose SeaFeats, SeaCLIP or Ensemble first: there is nothing to accept in the human layer.", "bad");
      return;
    }
    const changes = [];
    for (let i = 0; i < n; i++) {
      if (state.edits[i] === null && layer.conf[i] >= min) changes.push([i, layer.labels[i]]);
    }
    applyBatch(changes);
    state.acceptedFrom = layer;
    toast(changes.length ? `Accepted ${changes.length} cell${changes.length === 1 ? "" : "s"} from ${layer.name}` : "No unreviewed cell reaches that confidence.");
  }
  async function clearAll() {
    const changes = [];
    for (let i = 0; i < n; i++) if (state.edits[i] !== null) changes.push([i, null]);
    if (!changes.length) return;
    const ok = await dialog({ title: "Clear the review of this image?", body: h("p", {}, `${changes.length} reviewed cells become unreviewed (you can undo before saving).`),
      buttons: [{ label: "Keep", value: false }, { label: "Clear", value: true, danger: true, primary: true }] });
    if (ok) applyBatch(changes);
  }
  function labelName(l) {
    return l === UNCLASSIFIED ? "Unclassified" : l === null ? "unreviewed" : classes[l]?.name ?? String(l);
  }
  /** The class most cells show (reviewed, else the shown layer's); null when none. */
  function majorityLabel() {
    const tally = new Array(classes.length).fill(0);
    for (let i = 0; i < n; i++) {
      const l = display(i).label;
      if (l !== null && l >= 0 && l < classes.length) tally[l] += 1;
    }
    const best = tally.indexOf(Math.max(...tally));
    return tally[best] > 0 ? best : null;
  }
  function fillUnreviewed() {
    const changes = [];
    for (let i = 0; i < n; i++) if (state.edits[i] === null) changes.push([i, state.current]);
    applyBatch(changes);
    toast(changes.length ? `Filled ${changes.length} unreviewed cell${changes.length === 1 ? "" : "s"} with ${labelName(state.current)}` : "Every cell is reviewed already.");
  }
  function refreshFill() {
    fillBtn.textContent = `Fill unreviewed cells with ${labelName(state.current)}`;
  }
  function setOverlayHidden(hidden) {
    overlay.setHidden(hidden);
    if (hidden) hover.hidden = true;
    hideBtn.setAttribute("aria-pressed", String(hidden));
    hideBtn.firstChild.textContent = hidden ? "Show grid " : "Hide grid ";
    canvas.dataset.hidden = hidden ? "1" : "0";
  }
  function setPanMode(on) {
    overlay.panMode = on;
    panBtn.setAttribute("aria-pressed", String(on));
    stage.classList.toggle("pan-mode", on);
  }
  function showShownVersion() {
    const layer = layers[state.source];
    if (!layer) {
      shownVersion.textContent = state.source === "human" ? "Showing reviewed cells only." : "";
      chanceWarning.hidden = true;
      return;
    }
    const v = layer.version;
    shownVersion.textContent = `Showing ${layer.name}${v?.name ? ` (${v.name})` : ""}${v?.created_at ? `, trained ${v.created_at.slice(0, 10)}` : ""}.`;
    // Confidences near 1/number of classes: the model has hardly learnt anything yet.
    const chance = nearChance(layer.conf, classes.length);
    chanceWarning.hidden = !chance;
    if (chance) {
      chanceWarning.textContent = `Model barely trained: its confidence averages ${fmtPct(chance.mean)}, close to the ${fmtPct(chance.chance)} of a guess among ${classes.length} classes. Treat its cells as rough suggestions; train longer or review more cells.`;
    }
  }
  async function setTag(label) {
    const before = detail.label ?? null;
    try {
      if (label === null) await api.del(`/images/${imageId}/label`);
      else await api.put(`/images/${imageId}/label`, { label });
      detail.label = label;
      showTag();
      toast(label === null ? "Image tag removed" : `Image tagged ${classes[label].name}`, "ok");
      // The reasons (e.g. "contradicts its label") depend on the tag: ask again.
      const q = await reviewQueue(project.id).catch(() => null);
      showReasons(q?.items?.find((it) => it.image_id === imageId) || null, q);
    } catch (err) {
      tagSelect.value = before ?? "";
      toast(`Tag not changed: ${err.message}`, "bad");
    }
  }
  function pick(i) {
    if (i !== UNCLASSIFIED && (i < 0 || i >= classes.length)) return;
    if (i === UNCLASSIFIED && !project.unclassified_cells) return;
    state.current = i;
    overlay.previewLabel = i;
    refreshFill();
    picker.querySelectorAll(".class-btn").forEach((b) => {
      const on = Number(b.dataset.class) === i;
      b.setAttribute("aria-checked", String(on));
    });
  }
  function setSource(key) {
    if (key !== "human" && !layers[key]) return;
    state.source = key;
    for (const b of sourceSwitch.querySelectorAll("button")) b.setAttribute("aria-checked", String(b.dataset.source === key));
    overlay.setCells(Array.from({ length: n }, (_, i) => display(i)));
    acceptAllBtn.disabled = acceptAboveBtn.disabled = key === "human";
    showShownVersion();
  }
  function dirtyCells() {
    const out = [];
    for (let i = 0; i < n; i++) if (state.edits[i] !== state.base[i]) out.push(i);
    return out;
  }
  function refreshCounts() {
    counts.fill(0);
    let reviewed = 0;
    let hidden = 0;
    for (let i = 0; i < n; i++) {
      if (state.edits[i] === UNCLASSIFIED) hidden += 1;
      else if (state.edits[i] !== null) counts[state.edits[i]] += 1;
      if (state.edits[i] !== null) reviewed += 1;
    }
    counts.forEach((v, i) => { countEls[i].textContent = v ? String(v) : ""; });
    unclassifiedCount.textContent = hidden ? String(hidden) : "";
    progress.textContent = `${reviewed} of ${n} cells reviewed`;
  }
  function refreshButtons() {
    const dirty = dirtyCells().length;
    undoBtn.disabled = !state.undo.length;
    redoBtn.disabled = !state.redo.length;
    saveBtn.disabled = state.saving || !dirty;
    saveState.className = `save-state ${state.saving ? "" : state.stale ? "stale" : dirty ? "dirty" : "saved"}`;
    saveState.textContent = state.saving ? "Saving…"
      : state.stale ? `Out of date: ${state.stale}${dirty ? `; saving merges your ${dirty} change${dirty === 1 ? "" : "s"}` : ""}`
        : dirty ? `${dirty} unsaved change${dirty === 1 ? "" : "s"}` : "Saved";
    reloadBtn.hidden = !state.stale || Boolean(dirty);
    acceptAllBtn.disabled = acceptAboveBtn.disabled = state.source === "human";
  }

  function cellPayload(i) {
    const label = state.edits[i];
    const layer = layers[state.source];
    const fromPrediction = label !== null && layer && layer.labels[i] === label && state.acceptedFrom === layer;
    return {
      row: Math.floor(i / cols), col: i % cols, label,
      source: "human",
      from_prediction: Boolean(fromPrediction),
      model_version_id: fromPrediction ? layer.modelVersionId ?? null : null,
    };
  }

  async function save() {
    const changed = dirtyCells();
    if (!changed.length || state.saving) return true;
    state.saving = true;
    refreshButtons();
    try {
      const res = await api.put(`/images/${imageId}/cells`, { base_version: state.version, cells: changed.map(cellPayload) });
      adoptServer(res);
      state.stale = null;
      announceSave(res.version);
      state.saving = false;
      refreshButtons();
      const started = Object.entries(res.trainings_started || {});
      toast(started.length
        ? `Saved. Enough new labels: automatic retraining started (${started.map(([k, id]) => `${kindTitle(kinds, k)} job #${id}`).join(", ")}); the Jobs screen says when it ends and what became of it.`
        : "Saved", "ok", { carry: started.length > 0 });
      return true;
    } catch (err) {
      state.saving = false;
      refreshButtons();
      if (err instanceof ApiError && err.status === 409) return merge(err.problem);
      saveState.className = "save-state error";
      saveState.textContent = "Not saved";
      toast(`Not saved: ${err.message}`, "bad");
      return false;
    }
  }

  function adoptServer(res) {
    const cells = res?.cells ?? res?.current?.cells;
    if (!cells) return;
    state.version = res.version ?? res.current?.version ?? state.version;
    state.base = new Array(n).fill(null);
    for (const c of cells) state.base[c.row * cols + c.col] = c.label;
  }

  /** Who saved the version we did not have: this user in another tab, or someone else. */
  function savedByText(current) {
    if (current.saved_by != null && me && current.saved_by === me.id) return "You saved this image in another tab or window";
    if (current.saved_by != null) return "Another reviewer saved this image";
    return "This image was saved elsewhere";
  }

  /** Another reviewer, or this user in another tab, saved first: show their changes and
   *  let the user pick per cell. */
  async function merge(problem) {
    const current = problem?.current ?? problem;
    if (!current?.cells) {
      toast("Someone else changed this image; reload it to see their version.", "bad");
      return false;
    }
    const theirs = new Array(n).fill(null);
    for (const c of current.cells) theirs[c.row * cols + c.col] = c.label;
    const name = labelName;
    const mineSelf = current.saved_by != null && me && current.saved_by === me.id;
    const them = mineSelf ? "the other tab" : "the other reviewer";
    const conflicts = [];
    const theirOnly = [];
    for (let i = 0; i < n; i++) {
      const mine = state.edits[i] !== state.base[i];
      const their = theirs[i] !== state.base[i];
      if (their && mine && theirs[i] !== state.edits[i]) conflicts.push(i);
      else if (their && !mine) theirOnly.push(i);
    }
    const choice = new Map();
    const rowsEl = conflicts.map((i) => {
      const sel = h("select", { "aria-label": `Cell row ${Math.floor(i / cols) + 1}, column ${(i % cols) + 1}` },
        h("option", { value: "mine" }, `${mineSelf ? "This tab" : "Mine"}: ${name(state.edits[i])}`),
        h("option", { value: "theirs" }, `${mineSelf ? "Other tab" : "Theirs"}: ${name(theirs[i])}`));
      choice.set(i, sel);
      return h("tr", {}, h("td", {}, `R${Math.floor(i / cols) + 1} C${(i % cols) + 1}`), h("td", {}, name(state.base[i])),
        h("td", {}, name(theirs[i])), h("td", {}, name(state.edits[i])), h("td", {}, sel));
    });
    const body = h("div", { id: "merge-dialog" },
      h("p", {}, `${savedByText(current)} while you worked here (version ${state.version} → ${current.version}).`),
      h("p", {}, `${theirOnly.length} of ${mineSelf ? "that tab's" : "their"} cell changes do not touch yours and are taken as they are.`),
      conflicts.length
        ? h("table", { class: "data merge-table" },
          h("thead", {}, h("tr", {}, h("th", {}, "Cell"), h("th", {}, "Before"), h("th", {}, mineSelf ? "Other tab" : "Theirs"), h("th", {}, mineSelf ? "This tab" : "Mine"), h("th", {}, "Keep"))),
          h("tbody", {}, rowsEl))
        : h("p", {}, `None of ${mineSelf ? "that tab's" : "their"} changes conflicts with yours.`),
    );
    const result = await dialog({ title: `Merge with ${them}'s changes`, body, wide: true,
      buttons: [
        { label: mineSelf ? "Take all of the other tab's" : "Take all of theirs", value: "theirs" },
        { label: "Merge and save", value: "merge", primary: true },
      ] });
    const mergedEdits = state.edits.slice();
    for (const i of theirOnly) mergedEdits[i] = theirs[i];
    for (const i of conflicts) {
      if (result === "theirs" || choice.get(i).value === "theirs") mergedEdits[i] = theirs[i];
    }
    if (result === "theirs") for (let i = 0; i < n; i++) mergedEdits[i] = theirs[i];
    state.base = theirs;
    state.version = current.version;
    state.stale = null;
    state.undo = [];
    state.redo = [];
    for (let i = 0; i < n; i++) paintCell(i, mergedEdits[i], false);
    refreshCounts();
    refreshButtons();
    if (result === null) return false;
    return dirtyCells().length ? save() : true;
  }

  // ---------- hover, keyboard
  function cellText(i) {
    const r = Math.floor(i / cols);
    const c = i % cols;
    const parts = [`Row ${r + 1}, column ${c + 1}`];
    if (state.edits[i] !== null) parts.push(`reviewed: ${labelName(state.edits[i])}`);
    else parts.push("unreviewed");
    for (const key of ["seafeats", "seaclip", "ensemble"]) {
      const layer = layers[key];
      if (layer) parts.push(`${layer.name}: ${classes[layer.labels[i]]?.name} ${fmtPct(layer.conf[i])}`);
    }
    return parts;
  }
  function showHover(i, e) {
    if (i < 0 || overlay.invisible) {
      hover.hidden = true;
      return;
    }
    const r = Math.floor(i / cols);
    const c = i % cols;
    const rowsEl = [];
    for (const key of ["seafeats", "seaclip", "ensemble"]) {
      const layer = layers[key];
      if (!layer) continue;
      const cls = classes[layer.labels[i]];
      rowsEl.push(h("tr", {}, h("td", {}, layer.name), h("td", {}, h("span", { class: "dot", style: { background: cls?.colour } }), ` ${cls?.name}`),
        h("td", { class: "num" }, fmtPct(layer.conf[i]))));
    }
    const reviewed = state.edits[i] !== null ? labelName(state.edits[i]) : null;
    clear(hover).append(
      h("b", {}, `Row ${r + 1}, column ${c + 1}`),
      h("div", {}, reviewed ? `Reviewed: ${reviewed}` : "Not reviewed"),
      rowsEl.length ? h("table", { class: "hover-table" }, h("tbody", {}, rowsEl)) : h("div", { class: "muted" }, "No prediction yet"),
    );
    hover.hidden = false;
    const rect = stage.getBoundingClientRect();
    const x = e.clientX - rect.left;
    const y = e.clientY - rect.top;
    const w = hover.offsetWidth + 16;
    const hh = hover.offsetHeight + 16;
    // Keep the card inside the photo: flip to the other side of the pointer near edges.
    hover.style.left = `${x + w > rect.width ? Math.max(0, x - w) : x}px`;
    hover.style.top = `${y + hh > rect.height ? Math.max(0, y - hh) : y}px`;
  }
  function describe(i) {
    announce.textContent = cellText(i).join(", ");
  }
  canvas.addEventListener("focus", () => {
    // Keyboard focus shows the cell cursor; a mouse click does not.
    if (canvas.matches(":focus-visible")) overlay.setCursor(Math.max(overlay.cursor, 0), true);
  });
  canvas.addEventListener("keyup", () => {
    if (!overlay.showCursor) overlay.setCursor(Math.max(overlay.cursor, 0), true);
  });
  canvas.addEventListener("blur", () => overlay.setCursor(overlay.cursor, false));
  canvas.addEventListener("keydown", (e) => {
    const cur = Math.max(overlay.cursor, 0);
    const r = Math.floor(cur / cols);
    const c = cur % cols;
    const moves = { ArrowLeft: [0, -1], ArrowRight: [0, 1], ArrowUp: [-1, 0], ArrowDown: [1, 0] };
    if (moves[e.key]) {
      const [dr, dc] = moves[e.key];
      const nr = Math.max(0, Math.min(rows - 1, r + dr));
      const nc = Math.max(0, Math.min(cols - 1, c + dc));
      overlay.setCursor(nr * cols + nc, true);
      if (e.shiftKey) {
        state.stroke = [];
        paintCell(nr * cols + nc, state.current);
        endStroke();
      }
      e.preventDefault();
    } else if (e.key === " " || e.key === "Enter") {
      state.stroke = [];
      paintCell(cur, state.current);
      endStroke();
      describe(cur);
      e.preventDefault();
    } else if (e.key === "Delete" || e.key === "Backspace") {
      state.stroke = [];
      paintCell(cur, null);
      endStroke();
      describe(cur);
      e.preventDefault();
    }
  });

  const onKey = (e) => {
    if (document.querySelector("dialog[open]")) return;
    if (isTyping(e)) return;
    const mod = e.ctrlKey || e.metaKey;
    if (mod && e.key.toLowerCase() === "s") {
      e.preventDefault();
      save();
    } else if (mod && e.key.toLowerCase() === "z") {
      e.preventDefault();
      if (e.shiftKey) redo();
      else undo();
    } else if (mod && e.key.toLowerCase() === "y") {
      e.preventDefault();
      redo();
    } else if (mod || e.altKey) {
      /* leave browser shortcuts alone */
    } else if (/^[1-9]$/.test(e.key)) {
      pick(Number(e.key) - 1);
      e.preventDefault();
    } else if (e.key === "u" && project.unclassified_cells) {
      pick(UNCLASSIFIED);
    } else if (e.key === "h") {
      setOverlayHidden(!overlay.hidden);
    } else if (e.key === "m") {
      setPanMode(!overlay.panMode);
    } else if (e.key === "+" || e.key === "=") {
      zoom.zoomBy(1.6);
    } else if (e.key === "-") {
      zoom.zoomBy(1 / 1.6);
    } else if (e.key === "0") {
      zoom.fit();
    } else if (e.key === "n" || e.key === "PageDown") {
      go(1);
      e.preventDefault();
    } else if (e.key === "p" || e.key === "PageUp") {
      go(-1);
      e.preventDefault();
    } else if (e.key === "a") {
      accept(state.threshold);
    } else if (e.key === "A") {
      accept(0);
    } else if (e.key === "v") {
      const keys = sources.map(([k]) => k).filter((k) => k === "human" || layers[k]);
      setSource(keys[(keys.indexOf(state.source) + 1) % keys.length]);
    }
  };
  document.addEventListener("keydown", onKey);

  const beforeUnload = (e) => {
    if (dirtyCells().length) {
      e.preventDefault();
      e.returnValue = "";
    }
  };
  window.addEventListener("beforeunload", beforeUnload);

  // A tab goes stale when the image is saved elsewhere: another tab of this browser says
  // so at once (BroadcastChannel); any other change is found when the tab is looked at
  // again. A stale tab never claims "Saved".
  const channel = "BroadcastChannel" in window ? new BroadcastChannel("seagrass.review") : null;
  function announceSave(version) {
    channel?.postMessage({ imageId, version });
  }
  if (channel) {
    channel.onmessage = (e) => {
      if (e.data?.imageId === imageId && e.data.version > state.version) checkStale();
    };
  }
  async function checkStale() {
    if (state.saving) return;
    try {
      const cur = await api.get(`/images/${imageId}/cells`);
      if (cur.version > state.version && !state.saving) {
        const own = cur.saved_by != null && me && cur.saved_by === me.id;
        const who = own ? "saved in your other tab" : cur.saved_by != null ? "another reviewer saved" : "saved elsewhere";
        state.stale = `${who} (version ${cur.version})`;
        state.latest = cur;
        refreshButtons();
      }
    } catch {
      /* offline: checked again next time the tab is looked at */
    }
  }
  const onVisible = () => { if (document.visibilityState === "visible") checkStale(); };
  window.addEventListener("focus", checkStale);
  document.addEventListener("visibilitychange", onVisible);
  function loadLatest() {
    const cur = state.latest;
    if (!cur) return;
    adoptServer(cur);
    state.stale = null;
    state.undo = [];
    state.redo = [];
    for (let i = 0; i < n; i++) paintCell(i, state.base[i], false);
    refreshCounts();
    refreshButtons();
  }

  async function go(delta) {
    const target = delta > 0 ? nb.next : nb.prev;
    if (!target) return;
    // Save on the way: the next image opens only once this one is safe.
    if (dirtyCells().length && !(await save())) return;
    navigate(`/p/${project.id}/review/${target}`);
  }

  return () => {
    document.removeEventListener("keydown", onKey);
    window.removeEventListener("focus", checkStale);
    document.removeEventListener("visibilitychange", onVisible);
    channel?.close();
    zoom.destroy();
    window.removeEventListener("beforeunload", beforeUnload);
    window.removeEventListener("resize", fit);
    ro.disconnect();
    overlay.destroy();
    if (dirtyCells().length) {
      // Leaving by the nav bar: keep the work rather than drop it silently.
      api.put(`/images/${imageId}/cells`, { base_version: state.version, cells: dirtyCells().map(cellPayload) })
        .then(() => toast("Saved your review changes", "ok"))
        .catch((err) => toast(`Review changes of ${detail.original_filename} not saved: ${err.message}`, "bad", { sticky: true }));
    }
  };
}

/** Queue first (server's ranking), then every other image in the gallery's order;
 *  remembered for the tab with the queue's length. */
function queueOrder(pid, queue, gallery) {
  const head = (queue?.items || []).map((it) => it.image_id);
  const inHead = new Set(head);
  const ids = [...head, ...gallery.filter((id) => !inHead.has(id))];
  saveQueueOrder(pid, { ids, queued: head.length });
  return ids;
}
