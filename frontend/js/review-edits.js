// The reviewer's cell labels for one image, without the DOM: what the server holds
// (base), the working copy (edits), strokes and their undo/redo, and the batches the
// review tools apply (accept, fill, clear, merge). Labels are row-major, null for a cell
// nobody reviewed, UNCLASSIFIED for a hidden one.

import { UNCLASSIFIED } from "./grid-geometry.js";

/** Row-major labels of `n` cells from the server's [{row, col, label}] list. */
export function labelsFromCells(cells, n, cols) {
  const labels = new Array(n).fill(null);
  for (const c of cells || []) labels[c.row * cols + c.col] = c.label;
  return labels;
}

/**
 * Working labels and their history. A stroke (one drag, one key, one batch) is one undo
 * step: a list of [cell, before, after]. `onCell(i)` hears of every cell that changed, so
 * the screen repaints just those.
 */
export class CellEdits {
  constructor({ n, cols, cells, version = 0, onCell = () => {} }) {
    this.n = n;
    this.cols = cols;
    this.version = version;
    this.base = labelsFromCells(cells, n, cols);
    // The server's rows behind `base` (source, version): what an undo after leaving restores.
    this.baseCells = cells || [];
    this.edits = this.base.slice();
    this.undoStack = [];
    this.redoStack = [];
    this.stroke = null;
    this.onCell = onCell;
  }

  /** Set one cell; recorded in the open stroke unless `record` is false. */
  paint(i, label, record = true) {
    const before = this.edits[i];
    if (before === label) return;
    this.edits[i] = label;
    if (record && this.stroke) this.stroke.push([i, before, label]);
    this.onCell(i);
  }

  beginStroke() {
    this.stroke = [];
  }

  endStroke() {
    if (this.stroke?.length) {
      this.undoStack.push(this.stroke);
      this.redoStack = [];
    }
    this.stroke = null;
  }

  /** Undo the open stroke unseen (the first finger of a pinch painted before the second came down). */
  cancelStroke() {
    this.revert(this.stroke || []);
    this.stroke = null;
  }

  /** [[cell, label], ...] as one undo step. */
  applyBatch(changes) {
    this.beginStroke();
    for (const [i, label] of changes) this.paint(i, label);
    this.endStroke();
  }

  revert(stroke) {
    for (let k = stroke.length - 1; k >= 0; k--) this.paint(stroke[k][0], stroke[k][1], false);
  }

  /** Whether there was a step to undo. */
  undo() {
    const stroke = this.undoStack.pop();
    if (!stroke) return false;
    this.revert(stroke);
    this.redoStack.push(stroke);
    return true;
  }

  redo() {
    const stroke = this.redoStack.pop();
    if (!stroke) return false;
    for (const [i, , after] of stroke) this.paint(i, after, false);
    this.undoStack.push(stroke);
    return true;
  }

  /** Cells whose working label differs from the server's. */
  dirty() {
    const out = [];
    for (let i = 0; i < this.n; i++) if (this.edits[i] !== this.base[i]) out.push(i);
    return out;
  }

  /** Take the server's cells and version from a save's answer (or a 409's `current`). */
  adoptServer(res) {
    const cells = res?.cells ?? res?.current?.cells;
    if (!cells) return;
    this.version = res.version ?? res.current?.version ?? this.version;
    this.base = labelsFromCells(cells, this.n, this.cols);
    this.baseCells = cells;
  }

  /** Show `labels` as the working copy with no history (after a merge or a reload). */
  replaceAll(labels) {
    this.undoStack = [];
    this.redoStack = [];
    for (let i = 0; i < this.n; i++) this.paint(i, labels[i], false);
  }
}

/** What the grid draws for a cell: the reviewed label, else the shown layer's suggestion. */
export function displayCell(reviewed, layer, i) {
  const conf = layer ? layer.conf[i] : null;
  if (reviewed !== null) return { label: reviewed, reviewed: true, conf };
  if (layer) return { label: layer.labels[i], reviewed: false, conf };
  return { label: null, reviewed: false, conf: null };
}

/** The layer's labels for the unreviewed cells it is at least `min` sure of. */
export function acceptChanges(edits, layer, min) {
  const changes = [];
  for (let i = 0; i < edits.length; i++) {
    if (edits[i] === null && layer.conf[i] >= min) changes.push([i, layer.labels[i]]);
  }
  return changes;
}

/**
 * What accepting at `min` would do, before it is done: {cells, share (of the image's
 * cells), expectedErrors}. The cells are exactly acceptChanges'; a cell shown at
 * confidence p is wrong with probability 1 - p, so the expected number of wrong cells
 * among them is the sum of (1 - p) (only meaningful where the confidence is calibrated).
 */
export function acceptPreview(edits, layer, min) {
  const changes = acceptChanges(edits, layer, min);
  let expectedErrors = 0;
  for (const [i] of changes) expectedErrors += 1 - layer.conf[i];
  return { cells: changes.length, share: edits.length ? changes.length / edits.length : 0, expectedErrors };
}

/** `label` for every unreviewed cell. */
export function fillChanges(edits, label) {
  const changes = [];
  for (let i = 0; i < edits.length; i++) if (edits[i] === null) changes.push([i, label]);
  return changes;
}

/** Every reviewed cell back to unreviewed. */
export function clearChanges(edits) {
  const changes = [];
  for (let i = 0; i < edits.length; i++) if (edits[i] !== null) changes.push([i, null]);
  return changes;
}

/** {counts (per class), reviewed, hidden}: hidden (UNCLASSIFIED) cells count as reviewed only. */
export function tallyLabels(edits, numClasses) {
  const counts = new Array(numClasses).fill(0);
  let reviewed = 0;
  let hidden = 0;
  for (const label of edits) {
    if (label === UNCLASSIFIED) hidden += 1;
    else if (label !== null) counts[label] += 1;
    if (label !== null) reviewed += 1;
  }
  return { counts, reviewed, hidden };
}

/** The class most of `labels` show; null when none shows a class. */
export function majorityLabel(labels, numClasses) {
  const tally = new Array(numClasses).fill(0);
  for (const l of labels) {
    if (l !== null && l >= 0 && l < numClasses) tally[l] += 1;
  }
  const best = tally.indexOf(Math.max(...tally));
  return tally[best] > 0 ? best : null;
}

/**
 * Someone saved `theirs` over our `base`: {conflicts} are cells both changed to different
 * labels, {theirOnly} cells only they changed (taken as they are).
 */
export function mergePlan(base, edits, theirs) {
  const conflicts = [];
  const theirOnly = [];
  for (let i = 0; i < base.length; i++) {
    const mine = edits[i] !== base[i];
    const their = theirs[i] !== base[i];
    if (their && mine && theirs[i] !== edits[i]) conflicts.push(i);
    else if (their && !mine) theirOnly.push(i);
  }
  return { conflicts, theirOnly };
}

/** The merged labels: theirs where only they changed, where `keepTheirs(i)` says so, or everywhere with `takeAll`. */
export function mergedLabels(edits, theirs, plan, keepTheirs, takeAll) {
  if (takeAll) return theirs.slice();
  const merged = edits.slice();
  for (const i of plan.theirOnly) merged[i] = theirs[i];
  for (const i of plan.conflicts) if (keepTheirs(i)) merged[i] = theirs[i];
  return merged;
}

/** One cell of a save: a label taken unchanged from an accepted layer says which version suggested it. */
export function cellPayload(i, { edits, cols, layer, acceptedFrom }) {
  const label = edits[i];
  const fromPrediction = label !== null && layer && layer.labels[i] === label && acceptedFrom === layer;
  return {
    row: Math.floor(i / cols), col: i % cols, label,
    source: "human",
    from_prediction: Boolean(fromPrediction),
    model_version_id: fromPrediction ? layer.modelVersionId ?? null : null,
  };
}

/**
 * The cell writes that put cells `indices` back as the server's rows `before` had them
 * (a cell absent there is unreviewed again): the undo of a save made on leaving.
 */
export function restoreCells(indices, before, cols) {
  const byIndex = new Map((before || []).map((c) => [c.row * cols + c.col, c]));
  return indices.map((i) => {
    const row = Math.floor(i / cols);
    const col = i % cols;
    const old = byIndex.get(i);
    if (!old) return { row, col, label: null, source: "human", from_prediction: false, model_version_id: null };
    return { row, col, label: old.label, source: old.source ?? "human", from_prediction: Boolean(old.from_prediction), model_version_id: old.model_version_id ?? null };
  });
}

/** What a save on leaving says it kept: "Saved 3 cells on IMG_0012.jpg". */
export function leaveSummary(count, filename) {
  return `Saved ${count} cell${count === 1 ? "" : "s"} on ${filename}`;
}
