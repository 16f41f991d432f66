// Reads shared by several screens: image pages, the review order, prediction layers.

import { api, BASE } from "./api.js";

const PAGE_LIMIT = 500;

export function imageUrl(id, kind = "thumbnail") {
  return `${BASE}/images/${id}/${kind}`;
}

/**
 * Every image of a project matching `filters`, page by page (keyset cursor). Calls
 * onPage(itemsSoFar, done) after each page so screens can render while it loads.
 */
export async function loadImages(pid, filters = {}, onPage = () => {}, signal) {
  const items = [];
  let cursor = null;
  for (;;) {
    const data = await api.get(`/projects/${pid}/images`, { query: { ...filters, limit: PAGE_LIMIT, cursor }, signal });
    items.push(...data.items);
    cursor = data.next_cursor;
    onPage(items, !cursor);
    if (!cursor) return items;
  }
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

const KIND_NAMES = { seafeats: "SeaFeats", seaclip: "SeaCLIP", ensemble: "Ensemble" };

/**
 * One layer per model kind for an image: the prediction of the kind's active version,
 * else its newest. Each layer: {name, modelVersionId, labels[i], conf[i], probs[i]}.
 */
export async function predictionLayers(pid, imageId) {
  const [preds, versions] = await Promise.all([
    api.get(`/projects/${pid}/images/${imageId}/predictions`),
    modelVersions(pid),
  ]);
  const byId = new Map(versions.map((v) => [v.id, v]));
  const layers = {};
  for (const kind of Object.keys(KIND_NAMES)) {
    const mine = preds.filter((p) => byId.get(p.model_version_id)?.kind === kind);
    if (!mine.length) continue;
    const pick = mine.find((p) => byId.get(p.model_version_id)?.status === "active") || mine[0];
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
    layers[kind] = { name: KIND_NAMES[kind], modelVersionId: pick.model_version_id, labels, conf, probs,
      version: byId.get(pick.model_version_id) };
  }
  return layers;
}

/** The project's model for predictions, as the server picks it: the most recently
 *  promoted active version. */
export function latestActive(versions) {
  const active = versions.filter((v) => v.status === "active");
  active.sort((a, b) => String(b.promoted_at || "").localeCompare(String(a.promoted_at || "")) || b.id - a.id);
  return active[0] || null;
}

/** Per-image confidence (1 - normalised entropy) from the active model's predictions. */
export async function imageConfidence(pid) {
  const versions = await modelVersions(pid).catch(() => []);
  const active = latestActive(versions);
  if (!active) return { model: null, byImage: new Map() };
  const byImage = new Map();
  let after = 0;
  for (;;) {
    const rows = await api.get(`/projects/${pid}/predictions`, { query: { model_version_id: active.id, limit: 1000, after } });
    for (const p of rows) byImage.set(p.image_id, 1 - p.uncertainty);
    if (rows.length < 1000) break;
    after = rows[rows.length - 1].id;
  }
  return { model: active, byImage };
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
