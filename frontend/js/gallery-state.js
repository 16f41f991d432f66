// The gallery's state without the DOM: filters and the list query they make, sort
// orders, the selection and focus, the keys, the virtual grid's geometry and what each
// tile says. gallery.js and gallery-grid.js show it.

import { fmtPct } from "./ui.js";
import { plural } from "./words.js";

export const GAP = 10;
// Small enough for seven columns (three rows in view) at 1280x720 and two at phone width.
export const MIN_TILE = 128;
const INFO_H = 40;
export const REVIEW_LABEL = { none: "Unreviewed", partly: "Partly reviewed", reviewed: "Reviewed" };

export const SORTS = {
  upload: ["Upload order", (a, b) => a.id - b.id],
  newest: ["Newest first", (a, b) => b.id - a.id],
  filename: ["File name", (a, b) => a.original_filename.localeCompare(b.original_filename, undefined, { numeric: true })],
  site: ["Site", (a, b) => (a.site || "\uffff").localeCompare(b.site || "\uffff") || a.id - b.id],
  uncertain: ["Least confident first", (a, b, conf) => (conf.get(a.id) ?? 2) - (conf.get(b.id) ?? 2) || a.id - b.id],
  unreviewed: ["Least reviewed first", (a, b) => a.cells_reviewed - b.cells_reviewed || a.id - b.id],
  label: ["Image tag", (a, b) => (a.label ?? 99) - (b.label ?? 99) || a.id - b.id],
};

/** {filters, sortKey} from what the tab remembered (an object, possibly empty). */
export function restoreFilters(saved) {
  return {
    filters: { tag: saved.tag ?? "", review: saved.review ?? "", site: saved.site ?? "", filename: saved.filename ?? "", confMax: saved.confMax ?? "" },
    sortKey: saved.sort ?? "upload",
  };
}

export function hasFilter(filters) {
  return Object.values(filters).some(Boolean);
}

/** The image list's query parameters for `filters`. */
export function listQuery(filters) {
  const query = {};
  if (filters.tag === "unlabelled") query.unlabelled = true;
  else if (filters.tag !== "") query.label = filters.tag;
  if (filters.review) query.review = filters.review;
  if (filters.site) query.site = filters.site;
  if (filters.filename) query.filename = filters.filename;
  if (filters.confMax) query.uncertainty_min = (1 - Number(filters.confMax)).toFixed(2);
  return query;
}

/** `all` in the order `sortKey` names (upload order for an unknown one); `conf` by image id. */
export function sortedView(all, sortKey, conf) {
  const cmp = SORTS[sortKey]?.[1] || SORTS.upload[1];
  return all.slice().sort((a, b) => cmp(a, b, conf));
}

/** File names that more than one image has (shown with their folder). */
export function sharedFileNames(all) {
  const names = new Map();
  for (const it of all) names.set(it.original_filename, (names.get(it.original_filename) || 0) + 1);
  return new Set([...names].filter(([, n]) => n > 1).map(([name]) => name));
}

export function siteNames(all) {
  return [...new Set(all.map((it) => it.site).filter(Boolean))].sort();
}

export const isTagged = (it) => it.label !== null && it.label !== undefined;

export function countText(shown, doneLoading, tagged) {
  return `${plural(shown, "image")}${doneLoading ? "" : " so far…"} · ${tagged} tagged`;
}

/** The photos no model can map ({id, name, reason}), left out of tagging and prediction. */
export function unmappablePhotos(whole) {
  return whole.filter((it) => it.unmappable).map((it) => ({ id: it.id, name: it.original_filename, reason: it.unmappable_reason || "no model can map it" }));
}

/** {cols, tileW, tileH} of tiles filling `width`. */
export function gridMetrics(width) {
  const cols = Math.max(1, Math.floor((width + GAP) / (MIN_TILE + GAP)));
  const tileW = (width - GAP * (cols - 1)) / cols;
  return { cols, tileW, tileH: Math.round(tileW * 0.72) + INFO_H };
}

/** [first, last) of the tiles to keep in the DOM: the rows in view and two either side. */
export function visibleRange({ top, height, rowH, cols, total }) {
  const first = Math.max(0, Math.floor(top / rowH) - 2) * cols;
  const last = Math.min(total, (Math.ceil((top + height) / rowH) + 2) * cols);
  return [first, last];
}

/** Everything a tile shows of image `it` as text; `sig` changes whenever any of it does. */
export function tileFacts(it, { classes, conf, confModel, sharedNames, total }) {
  const label = isTagged(it) ? classes[it.label] : null;
  const c = conf.get(it.id);
  const shared = sharedNames.has(it.original_filename);
  const state = it.review_state || "none";
  // Same-named files from different folders carry their folder, or they look alike.
  const where = it.folder && shared ? `${it.folder}/` : "";
  // A photo no model can map says so where its confidence would be (why: in its title).
  const confText = it.unmappable ? "cannot map" : c !== undefined ? `conf ${fmtPct(c)}` : "conf –";
  const confTitle = it.unmappable ? it.unmappable_reason || "No model can map this photo" : c === undefined ? "No prediction yet" : confModel ? `Confidence of ${confModel.label}` : "";
  return {
    sig: `${it.label}|${it.review_state}|${it.cells_reviewed}|${c}|${it.site}|${shared}|${it.unmappable}`,
    label,
    badgeClass: `badge ${state === "reviewed" ? "ok" : state === "partly" ? "warn" : "neutral"}`,
    badgeTitle: `${REVIEW_LABEL[state]}: ${it.cells_reviewed} of ${plural(total, "cell")}`,
    badgeText: `${state === "reviewed" ? "✓ " : ""}${it.cells_reviewed}/${total}`,
    name: `${where}${it.original_filename}`,
    nameTitle: it.folder ? `${it.folder}/${it.original_filename}` : it.original_filename,
    // Short either way: narrow tiles keep the site name readable beside it.
    conf: confText,
    confTitle,
    ariaLabel: `${where}${it.original_filename}, ${label ? `tagged ${label.name}` : "untagged"}, ${REVIEW_LABEL[state]}${it.unmappable ? ", cannot be mapped" : ""}`,
  };
}

/**
 * Focus (the tile the keys act on), the selection (image ids) and the anchor that
 * Shift-extends a range from.
 */
export class Selection {
  constructor() {
    this.focus = 0;
    this.anchor = 0;
    this.selected = new Set();
  }

  /** Move focus to `to` (kept inside `view`); `extend` selects from the anchor to it. */
  moveFocus(view, to, extend = false) {
    if (!view.length) return false;
    this.focus = Math.max(0, Math.min(view.length - 1, to));
    if (extend) {
      const [a, b] = [Math.min(this.anchor, this.focus), Math.max(this.anchor, this.focus)];
      for (let i = a; i <= b; i++) this.selected.add(view[i].id);
    } else this.anchor = this.focus;
    return true;
  }

  toggle(id) {
    if (this.selected.has(id)) this.selected.delete(id);
    else this.selected.add(id);
  }

  /** Focus (and anchor) on tile `i`. */
  focusOn(i) {
    this.focus = this.anchor = i;
  }

  selectAll(view) {
    for (const it of view) this.selected.add(it.id);
  }

  /** Keep focus on image `keepId` in a new `view`, else as close to where it was as the view allows. */
  follow(view, keepId) {
    const idx = keepId !== undefined ? view.findIndex((it) => it.id === keepId) : -1;
    this.focus = idx >= 0 ? idx : Math.min(this.focus, Math.max(0, view.length - 1));
  }

  /** The images a tag applies to: the selection (`preferSelection`, or when focus is in it), else the focused one. */
  targets(view, preferSelection) {
    const { selected } = this;
    if (preferSelection && selected.size) return view.filter((it) => selected.has(it.id));
    const cur = view[this.focus];
    if (!cur) return [];
    if (selected.size > 1 && selected.has(cur.id)) return view.filter((it) => selected.has(it.id));
    return [cur];
  }
}

/** The tile a navigation key moves focus to, or null for other keys. */
export function navigationTarget(key, { focus, cols, perPage, total }) {
  const moves = {
    ArrowRight: focus + 1,
    ArrowLeft: focus - 1,
    ArrowDown: focus + cols,
    ArrowUp: focus - cols,
    PageDown: focus + perPage,
    PageUp: focus - perPage,
    Home: 0,
    End: total - 1,
  };
  return Object.hasOwn(moves, key) ? moves[key] : null;
}

/** The label a tag key sets (`0` clears: null); undefined for a key that tags nothing. */
export function tagKeyLabel(key, numClasses) {
  if (!/^[0-9]$/.test(key)) return undefined;
  const label = key === "0" ? null : Number(key) - 1;
  return label !== null && label >= numClasses ? undefined : label;
}
