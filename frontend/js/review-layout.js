// The review screen's elements: the stage (photo, grid canvas, zoom tools), the toolbar,
// the side panel's cards and the hover card. Buttons call the screen `s`
// (review-screen.js); what they show is filled in there.

import { h, clear, fmtPct } from "./ui.js";
import { UNCLASSIFIED } from "./grid-geometry.js";

const button = (attrs, ...children) => h("button", { class: "btn small", type: "button", ...attrs }, ...children);

/** The photo layer, the grid canvas over it, the hover card and the zoom tools. */
export function buildStage(s, { photo, rows, cols, classes }) {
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
  const zoomOut = button({ id: "zoom-out", "aria-label": "Zoom out (minus key)", onclick: () => s.zoom.zoomBy(1 / 1.6) }, "−");
  const zoomIn = button({ id: "zoom-in", "aria-label": "Zoom in (plus key)", onclick: () => s.zoom.zoomBy(1.6) }, "+");
  const zoomFit = button({ id: "zoom-fit", onclick: () => s.zoom.fit() }, "Fit ", h("kbd", {}, "0"));
  const zoomNative = button({ id: "zoom-native", title: "One photo pixel per screen pixel: the original's full detail", onclick: () => s.zoom.zoomToNative() }, "Full detail");
  const zoomLevel = h("span", { class: "small num zoom-level", id: "zoom-level", "aria-live": "polite" }, "Fitted");
  const panBtn = button({ id: "pan-mode", "aria-pressed": "false", onclick: () => s.setPanMode(!s.overlay.panMode) }, "Pan ", h("kbd", {}, "M"));
  const hideBtn = button({ id: "toggle-overlay", "aria-pressed": "false", onclick: () => s.setOverlayHidden(!s.overlay.hidden) }, "Hide grid ", h("kbd", {}, "H"));
  const stageTools = h("div", { class: "stage-tools", role: "toolbar", "aria-label": "Zoom and view" },
    zoomOut, zoomIn, zoomFit, zoomNative, zoomLevel, h("span", { class: "spacer" }), panBtn, hideBtn);
  const stageWrap = h("div", { class: "stage-wrap" }, stageTools, stage,
    h("p", { class: "small stage-hint" }, h("span", { class: "hint-mouse" }, "Wheel or pinch to zoom; drag with the right button, Alt or Pan to move."),
      h("span", { class: "hint-touch" }, "Pinch to zoom; drag with two fingers, or turn on Pan, to move.")));
  const announce = h("div", { class: "sr-only", "aria-live": "polite", id: "cell-announce" });
  return { stage, canvas, hover, loading, layer, zoomOut, zoomIn, zoomFit, zoomLevel, panBtn, hideBtn, stageWrap, announce };
}

/** Previous/next, the file name, the image tag, undo/redo and the save state. */
export function buildToolbar(s, { detail, classes }) {
  const saveState = h("span", { class: "save-state saved", id: "save-state", role: "status" }, "Saved");
  const reloadBtn = button({ id: "load-latest", hidden: true, onclick: () => s.loadLatest() }, "Load latest");
  const saveBtn = h("button", { class: "btn primary", type: "button", id: "save", onclick: () => s.save() }, "Save ", h("kbd", {}, "Ctrl S"));
  const undoBtn = button({ id: "undo", onclick: () => s.undo(), "aria-label": "Undo (Ctrl+Z)" }, "Undo");
  const redoBtn = button({ id: "redo", onclick: () => s.redo(), "aria-label": "Redo (Ctrl+Shift+Z)" }, "Redo");
  const prevBtn = button({ id: "prev", onclick: () => s.go(-1), "aria-label": "Previous image (P)" }, "← Prev");
  const nextBtn = button({ id: "next", onclick: () => s.go(1), "aria-label": "Next image (N)" }, "Next →");
  const position = h("span", { class: "muted small num", id: "position" });
  // The image tag, changeable here: the reasons below may say the cells contradict it.
  const tagDot = h("span", { class: "dot" });
  const tagSelect = h("select", { id: "image-tag", "aria-label": "Image tag" },
    h("option", { value: "" }, "not tagged"),
    ...classes.map((c, i) => h("option", { value: String(i) }, c.name)));
  tagSelect.value = detail.label ?? "";
  const tagChip = h("label", { class: "chip tag-chip", for: "image-tag" }, tagDot, "Image tag: ", tagSelect);
  tagSelect.addEventListener("change", () => s.setTag(tagSelect.value === "" ? null : Number(tagSelect.value)));
  const reasonsEl = h("div", { class: "queue-reasons", id: "queue-reasons", "aria-live": "polite" });
  const toolbar = h("div", { class: "review-toolbar" },
    prevBtn, nextBtn, position,
    h("span", { class: "title", title: detail.original_filename }, detail.original_filename),
    tagChip,
    detail.site ? h("span", { class: "chip" }, `Site: ${detail.site}`) : null,
    h("span", { class: "spacer" }), undoBtn, redoBtn, saveState, reloadBtn, saveBtn);
  return { toolbar, reasonsEl, saveState, reloadBtn, saveBtn, undoBtn, redoBtn, prevBtn, nextBtn, position, tagDot, tagSelect };
}

/** The "Show" card: which labels the grid shows, from which version, and the opacity. */
export function buildShowCard(s, { sources, layers, source }) {
  const sourceSwitch = h("div", { class: "segmented full", role: "radiogroup", "aria-label": "Labels shown" });
  for (const [key, label] of sources) {
    const available = key === "human" || layers[key];
    sourceSwitch.append(h("button", {
      type: "button", role: "radio", "data-source": key, disabled: !available,
      title: available ? (layers[key]?.name || "") : `No ${label} prediction for this image yet`,
      "aria-checked": String(source === key), onclick: () => s.setSource(key),
    }, label));
  }
  // Which versions these predictions come from (the server's serving rule).
  const servingNote = h("p", { class: "small muted", id: "review-serving" },
    layers.serving ? `Serving: ${layers.serving.label}` : "");
  // The version whose cells are on screen, by name (the overlay's source).
  const shownVersion = h("p", { class: "small shown-version", id: "shown-version", "aria-live": "polite" });
  const chanceWarning = h("p", { class: "notice small chance-warning", id: "chance-warning", role: "note", hidden: true });
  const noveltyWarning = h("p", { class: "notice small chance-warning", id: "novelty-warning", role: "note", hidden: true });
  sourceSwitch.addEventListener("keydown", (e) => {
    if (e.key !== "ArrowRight" && e.key !== "ArrowLeft") return;
    const next = s.stepSource(e.key === "ArrowRight");
    sourceSwitch.querySelector(`[data-source="${next}"]`).focus();
    e.preventDefault();
  });
  const opacity = h("input", { type: "range", id: "opacity", min: "0", max: "100", value: "45", style: { width: "100%" } });
  opacity.addEventListener("input", () => s.overlay.setOpacity(Number(opacity.value) / 100));
  const card = h("section", { class: "card" }, h("h3", {}, "Show"), sourceSwitch, servingNote,
    shownVersion, chanceWarning, noveltyWarning,
    h("div", { class: "field", style: { marginTop: "12px", marginBottom: 0 } },
      h("label", { for: "opacity" }, "Overlay opacity (0: nothing drawn)"), opacity));
  return { card, sourceSwitch, shownVersion, chanceWarning, noveltyWarning };
}

/** The "Paint class" card: one button per class (and Unclassified where allowed), with counts. */
export function buildPaintCard(s, { classes, current, unclassified }) {
  const countEls = [];
  const picker = h("div", { class: "class-picker", role: "radiogroup", "aria-label": "Paint class" });
  classes.forEach((c, i) => {
    const count = h("span", { class: "count" });
    countEls.push(count);
    picker.append(h("button", {
      type: "button", class: "class-btn", "data-class": String(i), role: "radio",
      "aria-checked": String(i === current),
      onclick: () => s.pick(i),
    },
    h("kbd", {}, i < 9 ? String(i + 1) : ""),
    h("span", { class: "sw", style: { background: c.colour } }, c.code),
    h("span", {}, c.name), count));
  });
  // A project may allow "Unclassified" for cells a fish or the frame hides.
  const unclassifiedCount = h("span", { class: "count" });
  if (unclassified) {
    picker.append(h("button", {
      type: "button", class: "class-btn", "data-class": String(UNCLASSIFIED), role: "radio", id: "pick-unclassified",
      "aria-checked": "false", title: "Hidden by a fish, the frame or murk: left out of training, metrics and cover",
      onclick: () => s.pick(UNCLASSIFIED),
    }, h("kbd", {}, "U"), h("span", { class: "sw unclassified" }, "?"), h("span", {}, "Unclassified"), unclassifiedCount));
  }
  const fillBtn = button({ id: "fill-unreviewed", class: "btn small fill-unreviewed", onclick: () => s.fillUnreviewed() });
  // What a drag does: paint the cells crossed, or fill the rectangle it spans (what
  // Shift+drag does with a mouse; a touch screen has no Shift).
  const modeSwitch = h("div", { class: "segmented paint-mode", id: "paint-mode", role: "radiogroup", "aria-label": "What a drag does" },
    ...[["cells", "Paint cells"], ["rect", "Fill rectangle"]].map(([mode, label]) => h("button", {
      type: "button", role: "radio", "data-mode": mode, "aria-checked": String(mode === "cells"), tabindex: mode === "cells" ? "0" : "-1",
      onclick: () => s.setRectMode(mode === "rect"),
    }, label)));
  // One tab stop; the arrow keys switch, as in any radio group.
  modeSwitch.addEventListener("keydown", (e) => {
    if (e.key !== "ArrowRight" && e.key !== "ArrowLeft") return;
    s.setRectMode(!s.overlay.rectMode);
    modeSwitch.querySelector("[aria-checked=true]").focus();
    e.preventDefault();
  });
  const card = h("section", { class: "card paint-card", id: "paint-card" }, h("h3", {}, "Paint class"), picker,
    h("div", { class: "paint-tools" }, modeSwitch, fillBtn),
    h("p", { class: "small muted paint-hint" },
      h("span", { class: "hint-mouse" }, "Click or drag across cells to paint; Shift+drag (or Fill rectangle) fills a rectangle."),
      h("span", { class: "hint-touch" }, "Tap or drag across cells to paint; with Fill rectangle a drag fills the rectangle it spans.")));
  return { card, picker, countEls, unclassifiedCount, fillBtn, modeSwitch };
}

/** The "Accept model labels" card: the confidence slider, accept buttons, progress, clear. */
export function buildAcceptCard(s, threshold) {
  const slider = h("input", { type: "range", id: "threshold", min: "50", max: "99", value: String(threshold * 100), style: { flex: 1 } });
  const thresholdOut = h("output", { for: "threshold", class: "num small", id: "threshold-out" }, fmtPct(threshold));
  const acceptAllBtn = button({ id: "accept-all", onclick: () => s.accept(0) }, "Accept all");
  const acceptAboveBtn = button({ id: "accept-above", onclick: () => s.accept(s.state.threshold) }, `Accept cells ≥ ${fmtPct(threshold)}`);
  slider.addEventListener("input", () => {
    const value = Number(slider.value) / 100;
    s.state.threshold = value;
    thresholdOut.textContent = fmtPct(value);
    acceptAboveBtn.textContent = `Accept cells ≥ ${fmtPct(value)}`;
    s.refreshPreview();
  });
  // What the threshold button would do, said before it is pressed.
  const acceptPreview = h("p", { class: "small accept-preview", id: "accept-preview", "aria-live": "polite" });
  const clearBtn = h("button", { class: "btn small ghost danger", type: "button", id: "clear-review", onclick: () => s.clearAll() }, "Clear my review");
  const progress = h("div", { class: "small muted num", id: "review-progress" });
  const card = h("section", { class: "card" }, h("h3", {}, "Accept model labels"),
    h("div", { class: "row", style: { gap: "8px" } }, h("label", { for: "threshold", class: "small" }, "Confidence"), slider, thresholdOut),
    acceptPreview,
    h("div", { class: "row", style: { gap: "8px", marginTop: "8px" } }, acceptAboveBtn, acceptAllBtn),
    h("div", { style: { marginTop: "10px" } }, progress),
    h("div", { class: "row", style: { marginTop: "8px" } }, clearBtn));
  return { card, acceptAllBtn, acceptAboveBtn, progress, acceptPreview };
}

/** The mark on a photo set aside for scoring (rs.scoringNote's words); null for the others. */
export function buildScoringNote(note) {
  return note ? h("p", { class: "notice scoring-note", id: "for-scoring" }, h("b", {}, note.title), ". ", note.text) : null;
}

/** The legend and the keyboard shortcuts. */
export function buildLegendCard(classes) {
  return h("section", { class: "card" }, h("h3", {}, "Legend"),
    h("div", { class: "legend-row" }, h("span", { class: "sq reviewed" }), "Reviewed by a person (solid, ✓)"),
    h("div", { class: "legend-row", style: { marginTop: "6px" } }, h("span", { class: "sq unreviewed" }), "Model suggestion, not reviewed (hatched)"),
    h("div", { class: "legend-row", style: { marginTop: "6px" } }, h("span", { class: "sq focus" }), "Least sure: look here first (review queue)"),
    h("hr", { class: "keyboard-help" }),
    h("div", { class: "shortcuts keyboard-help" },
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
      h("kbd", {}, "Ctrl S"), "save"));
}

/**
 * Fill the hover card and place it by the pointer `e`, flipped to the other side near the
 * stage's edges so it stays inside the photo. `rows`: {name, cls, conf} per model layer.
 */
export function showHoverCard({ hover, stage }, e, { title, reviewed, rows }) {
  const rowsEl = rows.map(({ name, cls, conf }) =>
    h("tr", {}, h("td", {}, name), h("td", {}, h("span", { class: "dot", style: { background: cls?.colour } }), ` ${cls?.name}`),
      h("td", { class: "num" }, fmtPct(conf))));
  clear(hover).append(
    h("b", {}, title),
    h("div", {}, reviewed),
    rowsEl.length ? h("table", { class: "hover-table" }, h("tbody", {}, rowsEl)) : h("div", { class: "muted" }, "No prediction yet"),
  );
  hover.hidden = false;
  const rect = stage.getBoundingClientRect();
  const x = e.clientX - rect.left;
  const y = e.clientY - rect.top;
  const w = hover.offsetWidth + 16;
  const hh = hover.offsetHeight + 16;
  hover.style.left = `${x + w > rect.width ? Math.max(0, x - w) : x}px`;
  hover.style.top = `${y + hh > rect.height ? Math.max(0, y - hh) : y}px`;
}
