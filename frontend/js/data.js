// Reads shared by several screens: image pages, the review order, prediction layers.

import { api, BASE } from "./api.js";

const PAGE_LIMIT = 500;

export function imageUrl(id, kind = "thumbnail") {
  return `${BASE}/images/${id}/${kind}`;
}

/**
 * Every image of a project matching `filters`, page by page (keyset cursor). Calls
 * onPage(itemsSoFar, done) after each page so screens can render while it loads.
 * `afterId` lists only images stored after that one (ids grow with every upload).
 */
export async function loadImages(pid, filters = {}, onPage = () => {}, signal, afterId = null) {
  const items = [];
  let cursor = afterId === null ? null : String(afterId);
  for (;;) {
    const data = await api.get(`/projects/${pid}/images`, { query: { ...filters, limit: PAGE_LIMIT, cursor }, signal });
    items.push(...data.items);
    cursor = data.next_cursor;
    onPage(items, !cursor);
    if (!cursor) return items;
  }
}

// An upload going on in the background tells the screen on show which images it stored
// or tagged, so the gallery grows as files arrive instead of waiting for a reload.
const IMAGES_CHANGED = "seagrass:images-changed";

export function announceImagesChanged(pid, ids) {
  if (ids.length) window.dispatchEvent(new CustomEvent(IMAGES_CHANGED, { detail: { pid, ids } }));
}

/** Calls fn(ids) when images of project `pid` were stored or tagged; returns the unsubscribe. */
export function onImagesChanged(pid, fn) {
  const listener = (event) => {
    if (event.detail.pid === pid) fn(event.detail.ids);
  };
  window.addEventListener(IMAGES_CHANGED, listener);
  return () => window.removeEventListener(IMAGES_CHANGED, listener);
}

const ORDER_KEY = (pid) => `seagrass.order.${pid}`;

/** The gallery remembers the order it shows, so review's next/previous follow it. */
export function saveImageOrder(pid, ids) {
  try {
    sessionStorage.setItem(ORDER_KEY(pid), JSON.stringify(ids));
  } catch {
    /* storage full: next/previous fall back to upload order */
  }
}

export async function loadImageOrder(pid, { fresh = false } = {}) {
  try {
    if (fresh) throw new Error("fresh");
    const saved = JSON.parse(sessionStorage.getItem(ORDER_KEY(pid)) || "null");
    if (Array.isArray(saved) && saved.length) return saved;
  } catch {
    /* ignore */
  }
  const items = await loadImages(pid);
  const ids = items.map((it) => it.id);
  saveImageOrder(pid, ids);
  return ids;
}

export function neighbours(order, id) {
  const index = order.indexOf(id);
  return {
    index,
    prev: index > 0 ? order[index - 1] : null,
    next: index >= 0 && index < order.length - 1 ? order[index + 1] : null,
  };
}

let versionsCache = { pid: null, at: 0, list: [] };
export async function modelVersions(pid, { fresh = false } = {}) {
  if (!fresh && versionsCache.pid === pid && Date.now() - versionsCache.at < 10000) return versionsCache.list;
  const list = await api.get(`/projects/${pid}/models`);
  versionsCache = { pid, at: Date.now(), list };
  return list;
}

let kindsRead = null;
/**
 * The server's model-kind registry by name ({title, artefact, ensemble_member, ...}),
 * read once per page load; screens name kinds with `kindTitle`.
 */
export function modelKinds() {
  kindsRead ||= api.get("/model-kinds")
    .then((list) => Object.fromEntries(list.map((k) => [k.name, k])))
    .catch((err) => { kindsRead = null; throw err; });
  return kindsRead;
}

/** A kind's name for people; the registry's name where it has no title. */
export function kindTitle(kinds, name) {
  return kinds[name]?.title || name;
}

/**
 * What answers for the project, as the server decides it (one rule, on the server):
 * {version_id, kind, member_ids, kinds, since, rule, label}. Read fresh, so a promote
 * shows on the next screen.
 */
export async function servingOf(pid) {
  const project = await api.get(`/projects/${pid}`);
  return project.serving || { version_id: null, member_ids: [], kinds: [], label: "no model yet" };
}

/**
 * One layer per model kind for an image, from the versions that serve the project (the
 * ensemble and each member). Each layer: {name, modelVersionId, labels[i], conf[i],
 * probs[i], version}; `layers.serving` is the server's serving block.
 */
export async function predictionLayers(pid, imageId) {
  const [preds, versions, serving, kinds] = await Promise.all([
    api.get(`/projects/${pid}/images/${imageId}/predictions`),
    modelVersions(pid, { fresh: true }),
    servingOf(pid),
    modelKinds().catch(() => ({})),
  ]);
  const byId = new Map(versions.map((v) => [v.id, v]));
  const wanted = [serving.version_id, ...serving.member_ids].filter((id) => id != null);
  const layers = {};
  for (const id of wanted) {
    const pick = preds.find((p) => p.model_version_id === id);
    const version = byId.get(id);
    if (!pick || !version || layers[version.kind]) continue;
    const labels = [];
    const conf = [];
    const probs = [];
    for (let r = 0; r < pick.rows; r++) {
      for (let c = 0; c < pick.cols; c++) {
        const p = pick.probs[r][c];
        const l = pick.labels[r][c];
        labels.push(l);
        probs.push(p);
        conf.push(p[l]);
      }
    }
    layers[version.kind] = { name: `${kindTitle(kinds, version.kind)} #${id}`, modelVersionId: id, labels, conf, probs, version, novelty: pick.novelty ?? null };
  }
  Object.defineProperty(layers, "serving", { value: serving, enumerable: false });
  return layers;
}

/** Per-image confidence (1 - normalised entropy) from the serving version's predictions. */
export async function imageConfidence(pid) {
  const serving = await servingOf(pid).catch(() => null);
  if (!serving || serving.version_id == null) return { model: null, serving, byImage: new Map() };
  const byImage = new Map();
  let after = 0;
  for (;;) {
    const rows = await api.get(`/projects/${pid}/predictions`, { query: { model_version_id: serving.version_id, limit: 1000, after } });
    for (const p of rows) byImage.set(p.image_id, 1 - p.uncertainty);
    if (rows.length < 1000) break;
    after = rows[rows.length - 1].id;
  }
  return { model: { id: serving.version_id, kind: serving.kind, label: serving.label }, serving, byImage };
}

const QUEUE_KEY = (pid) => `seagrass.queue.${pid}`;
const QUEUE_LIMIT = 200;

/**
 * The review queue (active learning): images whose unreviewed cells the models are least
 * sure about or disagree on, label contradictions first. One page of up to 200 items is
 * plenty for a review session; the ids are remembered so next/previous stay stable while
 * reviewed images drop out of the server's ranking.
 */
export async function reviewQueue(pid, { by = "entropy", cells = 5 } = {}) {
  return api.get(`/projects/${pid}/review-queue`, { query: { limit: QUEUE_LIMIT, by, cells } });
}

export function saveQueueOrder(pid, order) {
  try {
    sessionStorage.setItem(QUEUE_KEY(pid), JSON.stringify(order));
  } catch {
    /* storage full: the queue is fetched again next time */
  }
}

/** {ids, queued}: the review order, the queue's images first (the server's ranking), then
 *  every other image in the gallery's order; `queued` is the queue's length. */
export function queueOrder(queue, gallery) {
  const head = (queue?.items || []).map((it) => it.image_id);
  const inHead = new Set(head);
  return { ids: [...head, ...gallery.filter((id) => !inHead.has(id))], queued: head.length };
}

/** {ids, queued}: the remembered review order and how many of its head came from the queue. */
export function savedQueueOrder(pid) {
  try {
    const saved = JSON.parse(sessionStorage.getItem(QUEUE_KEY(pid)) || "null");
    if (saved && Array.isArray(saved.ids)) return { ids: saved.ids, queued: Number(saved.queued) || 0 };
  } catch {
    /* ignore */
  }
  return { ids: [], queued: 0 };
}

// A model whose mean confidence is within this share of the way from a uniform guess
// (1 / classes) to certainty has hardly learnt anything.
const NEAR_CHANCE_MARGIN = 0.15;

/** {mean, chance} when the confidences `conf` sit near chance for `numClasses`, else null. */
export function nearChance(conf, numClasses) {
  const values = (conf || []).filter((v) => Number.isFinite(v));
  if (!values.length || numClasses < 2) return null;
  const mean = values.reduce((a, b) => a + b, 0) / values.length;
  const chance = 1 / numClasses;
  return mean <= chance + NEAR_CHANCE_MARGIN * (1 - chance) ? { mean, chance } : null;
}

/** Where the project stands, in counts ({images, tagged, models, predicted, reviewed_cells,
 * reviewed_images, training}); next-step.js turns them into the next step. */
export function projectProgress(pid) {
  return api.get(`/projects/${pid}/progress`);
}

/** The warning for a stored prediction whose photo is unlike the model's training
 * photos (the server's `novelty`, see docs/api.md), or null when it is not flagged. */
export function noveltyWarning(novelty) {
  if (!novelty?.flagged || !Number.isFinite(novelty.percentile)) return null;
  const share = novelty.percentile >= 100 ? "any" : `${Math.floor(novelty.percentile)} %`;
  return `Unlike the training photos: this photo is further from the photos the model learnt from than ${share} of them (flagged past ${novelty.threshold_percentile} %). Another camera, site or water colour? Check its cells closely; reviewing a few such photos and retraining teaches the model this kind.`;
}
