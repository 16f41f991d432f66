// The review screen's decisions that need no DOM: which label sources there are, what
// the save state and the queue position say, which key does what. review-screen.js shows
// them.

import { UNCLASSIFIED } from "./grid-geometry.js";
import { fmtPct } from "./ui.js";
import { plural } from "./words.js";

/**
 * The label sources a reviewer switches between: the human labels, then every model kind
 * that writes predictions (encoders predict nothing), in the registry's order and with
 * its names; a layer of a kind the registry did not answer for comes last, by its name.
 */
export function labelSources(kinds, layers) {
  const sources = [["human", "Human"]];
  for (const kind of Object.values(kinds)) if (kind.artefact !== "encoder") sources.push([kind.name, kind.title]);
  for (const key of Object.keys(layers)) {
    if (key !== "serving" && !sources.some(([k]) => k === key)) sources.push([key, key]);
  }
  return sources;
}

/**
 * The source shown first: the registry's ensemble kind where the image has its layer,
 * else its first ensemble member, else any layer (the registry did not answer), else
 * the human labels.
 */
export function defaultSource(kinds, layers) {
  const list = Object.values(kinds);
  const pick = list.find((k) => k.artefact === "ensemble" && layers[k.name])
    ?? list.find((k) => k.ensemble_member && layers[k.name]);
  return pick?.name ?? Object.keys(layers).find((k) => k !== "serving") ?? "human";
}

/** The model layers this image has, in the order of `sources` (the hover card's and description's order). */
export function modelLayerKeys(sources, layers) {
  return sources.map(([k]) => k).filter((k) => k !== "human" && layers[k]);
}

/** The source keys that can be shown: the human labels and every layer this image has. */
export function shownSources(sources, layers) {
  return sources.map(([k]) => k).filter((k) => k === "human" || layers[k]);
}

/** The next (or, with forward false, previous) of `keys` after `current`, wrapping round. */
export function stepSource(keys, current, forward = true) {
  const i = keys.indexOf(current);
  return keys[(i + (forward ? 1 : keys.length - 1)) % keys.length];
}

export function labelName(classes, l) {
  return l === UNCLASSIFIED ? "Unclassified" : l === null ? "unreviewed" : classes[l]?.name ?? String(l);
}

/** A cell in words for screen readers: where, its review, what each model says. */
export function cellDescription(i, { cols, label, layers, classes, sources }) {
  const parts = [`Row ${Math.floor(i / cols) + 1}, column ${(i % cols) + 1}`];
  if (label !== null) parts.push(`reviewed: ${labelName(classes, label)}`);
  else parts.push("unreviewed");
  for (const key of modelLayerKeys(sources, layers)) {
    const layer = layers[key];
    parts.push(`${layer.name}: ${classes[layer.labels[i]]?.name} ${fmtPct(layer.conf[i])}`);
  }
  return parts.join(", ");
}

const changes = (n) => `${n} change${n === 1 ? "" : "s"}`;

/** {className, text} of the save state: saving, out of date (stale), unsaved changes, or saved. */
export function saveStatus({ saving, stale, dirty }) {
  const className = `save-state ${saving ? "" : stale ? "stale" : dirty ? "dirty" : "saved"}`;
  const text = saving ? "Saving…"
    : stale ? `Out of date: ${stale}${dirty ? `; saving merges your ${changes(dirty)}` : ""}`
      : dirty ? `${dirty} unsaved change${dirty === 1 ? "" : "s"}` : "Saved";
  return { className, text };
}

/** Whether the user `me` saved the cells `current` describes. */
export function savedBySelf(current, me) {
  return Boolean(current.saved_by != null && me && current.saved_by === me.id);
}

/** Who saved the version we did not have: this user in another tab, or someone else. */
export function savedByText(current, me) {
  if (savedBySelf(current, me)) return "You saved this image in another tab or window";
  if (current.saved_by != null) return "Another reviewer saved this image";
  return "This image was saved elsewhere";
}

/** Why a tab is out of date, for its save state. */
export function staleText(current, me) {
  const who = savedBySelf(current, me) ? "saved in your other tab" : current.saved_by != null ? "another reviewer saved" : "saved elsewhere";
  return `${who} (version ${current.version})`;
}

/** {text, title} of the position line: in the queue's head, elsewhere in the order, or nowhere. */
export function queuePosition(nb, queued, total) {
  const inQueue = nb.index >= 0 && nb.index < queued;
  return {
    text: nb.index < 0 ? "" : inQueue ? `Queue ${nb.index + 1} / ${queued}` : `${nb.index + 1} / ${total}`,
    title: inQueue ? "Position in the review queue: images the models are least sure about come first" : "",
  };
}

/** A queue reason's chip text. */
export function reasonText(reason, item) {
  if (reason.code === "for_scoring") return "for scoring: not used to train";
  if (reason.code === "contradicts_label") return "contradicts its label";
  if (reason.code === "models_disagree") return `models disagree on ${item.disagreements} cell${item.disagreements === 1 ? "" : "s"}`;
  if (reason.code === "uncertain") return "uncertain";
  return reason.code.replace(/_/g, " ");
}

/** The queue item's uncertain cells that lie inside this grid. */
export function queueSpots(item, rows, cols) {
  return (item.cells || []).filter((c) => c.row < rows && c.col < cols);
}

/** {text, atFit, atMax} of the zoom: "Fitted", or how much of the original's detail shows. */
export function zoomStatus(scale, { stageWidth, imageWidth, dpr, maxScale }) {
  const perPixel = (stageWidth / imageWidth) * scale * dpr;
  const atFit = scale <= 1.0001;
  return { text: atFit ? "Fitted" : `${Math.round(perPixel * 100)}% of full detail`, atFit, atMax: scale >= maxScale - 1e-6 };
}

const GRID_MOVES = { ArrowLeft: [0, -1], ArrowRight: [0, 1], ArrowUp: [-1, 0], ArrowDown: [1, 0] };

/** The cell an arrow key moves the grid cursor to (kept inside the grid); null for other keys. */
export function gridMove(key, cursor, rows, cols) {
  const move = GRID_MOVES[key];
  if (!move) return null;
  const r = Math.max(0, Math.min(rows - 1, Math.floor(cursor / cols) + move[0]));
  const c = Math.max(0, Math.min(cols - 1, (cursor % cols) + move[1]));
  return r * cols + c;
}

/**
 * The screen-wide review key `e` (a KeyboardEvent's key and modifiers) as
 * {action, arg, prevent}, or null for keys the screen leaves alone (browser shortcuts
 * among them). `unclassified`: whether the project lets cells be Unclassified.
 */
export function reviewKeyAction(e, { unclassified }) {
  const mod = e.ctrlKey || e.metaKey;
  const key = e.key;
  if (mod && key.toLowerCase() === "s") return { action: "save", prevent: true };
  if (mod && key.toLowerCase() === "z") return { action: e.shiftKey ? "redo" : "undo", prevent: true };
  if (mod && key.toLowerCase() === "y") return { action: "redo", prevent: true };
  if (mod || e.altKey) return null;
  if (/^[1-9]$/.test(key)) return { action: "pick", arg: Number(key) - 1, prevent: true };
  // Where Unclassified is off, U says so (and how to turn it on) rather than do nothing.
  if (key === "u") return unclassified ? { action: "pick", arg: UNCLASSIFIED } : { action: "unclassifiedOff" };
  const plain = {
    h: { action: "toggleGrid" },
    m: { action: "togglePan" },
    "+": { action: "zoomIn" },
    "=": { action: "zoomIn" },
    "-": { action: "zoomOut" },
    0: { action: "fit" },
    n: { action: "next", prevent: true },
    PageDown: { action: "next", prevent: true },
    p: { action: "prev", prevent: true },
    PageUp: { action: "prev", prevent: true },
    a: { action: "acceptAbove" },
    A: { action: "acceptAll" },
    v: { action: "nextSource" },
  };
  return Object.hasOwn(plain, key) ? plain[key] : null;
}

/** "about 9 cells" for an expected count of wrong cells. */
function aboutCells(expected) {
  if (expected < 0.5) return "under 1 cell";
  return `about ${plural(Math.round(expected), "cell")}`;
}

/**
 * The accept preview's line, from acceptPreview's numbers at threshold `min`, e.g.
 * "Accept ≥ 90%: 612 cells (74%), expected errors about 9 cells". `checked`: whether the
 * shown version's confidence was checked against reviewed photos (else the expected
 * errors are only the model's own guess, and the line says so).
 */
export function acceptPreviewText({ cells, share, expectedErrors }, min, checked) {
  if (!cells) return `Accept ≥ ${fmtPct(min)}: no unreviewed cell is that sure.`;
  const line = `Accept ≥ ${fmtPct(min)}: ${plural(cells, "cell")} (${fmtPct(share)}), expected errors ${aboutCells(expectedErrors)}`;
  return checked ? `${line}.` : `${line}, if the model's confidence is right: it is not checked against reviewed photos yet.`;
}

/** The review screen's mark on a photo set aside for scoring (null for the others). */
export function scoringNote(forScoring) {
  if (!forScoring) return null;
  return {
    title: "For scoring: not used to train",
    text: "Models never learn from this photo: your review of it checks whether a new model maps unseen photos better than the one in use.",
  };
}
