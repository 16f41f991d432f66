// Gallery: virtualised thumbnail grid (only visible rows exist in the DOM, so 10 000
// images scroll smoothly), filters and sort, multi-select, bulk and keyboard tagging.

import { api } from "./api.js";
import { h, clear, toast, isTyping, debounce, fmtPct } from "./ui.js";
import { imageUrl, loadImages, saveImageOrder, imageConfidence, modelVersions, reviewQueue, onImagesChanged } from "./data.js";
import { navigate } from "./state.js";
import { editMetadata } from "./metadata-edit.js";
import { perf } from "./grid-overlay.js";

const GAP = 10;
// Small enough for seven columns (three rows in view) at 1280x720 and two at phone width.
const MIN_TILE = 128;
const INFO_H = 40;
const REVIEW_LABEL = { none: "Unreviewed", partly: "Partly reviewed", reviewed: "Reviewed" };

const SORTS = {
  upload: ["Upload order", (a, b) => a.id - b.id],
  newest: ["Newest first", (a, b) => b.id - a.id],
  filename: ["File name", (a, b) => a.original_filename.localeCompare(b.original_filename, undefined, { numeric: true })],
  site: ["Site", (a, b) => (a.site || "\uffff").localeCompare(b.site || "\uffff") || a.id - b.id],
  uncertain: ["Least confident first", (a, b, conf) => (conf.get(a.id) ?? 2) - (conf.get(b.id) ?? 2) || a.id - b.id],
  unreviewed: ["Least reviewed first", (a, b) => a.cells_reviewed - b.cells_reviewed || a.id - b.id],
  label: ["Image tag", (a, b) => (a.label ?? 99) - (b.label ?? 99) || a.id - b.id],
};

export async function render(root, ctx) {
  const project = ctx.project;
  const classes = project.classList;
  const saved = JSON.parse(sessionStorage.getItem(`seagrass.gallery.${project.id}`) || "{}");
  const filters = { tag: saved.tag ?? "", review: saved.review ?? "", site: saved.site ?? "", filename: saved.filename ?? "", confMax: saved.confMax ?? "" };
  let sortKey = saved.sort ?? "upload";
  let all = [];
  let view = [];
  // File names that more than one loaded image has (shown with their folder).
  let sharedNames = new Set();
  let conf = new Map();
  let confModel = null;
  let focus = 0;
  let anchor = 0;
  const selected = new Set();
  let loadToken = 0;
  let doneLoading = false;

  // ---------- filters panel
  const tagSel = h("select", { id: "f-tag" },
    h("option", { value: "" }, "Any"),
    h("option", { value: "unlabelled" }, "Not tagged"),
    classes.map((c) => h("option", { value: String(c.index) }, c.name)));
  const reviewSel = h("select", { id: "f-review" },
    h("option", { value: "" }, "Any"),
    Object.entries(REVIEW_LABEL).map(([k, v]) => h("option", { value: k }, v)));
  const siteInput = h("input", { type: "text", id: "f-site", list: "site-list", placeholder: "All sites" });
  const siteList = h("datalist", { id: "site-list" });
  const nameInput = h("input", { type: "search", id: "f-name", placeholder: "Part of a file name" });
  const confSel = h("select", { id: "f-conf" },
    h("option", { value: "" }, "Any"),
    h("option", { value: "0.5" }, "Below 50 %"),
    h("option", { value: "0.7" }, "Below 70 %"),
    h("option", { value: "0.9" }, "Below 90 %"));
  const sortSel = h("select", { id: "f-sort" }, Object.entries(SORTS).map(([k, [label]]) => h("option", { value: k }, label)));
  tagSel.value = filters.tag;
  reviewSel.value = filters.review;
  siteInput.value = filters.site;
  nameInput.value = filters.filename;
  confSel.value = filters.confMax;
  sortSel.value = sortKey;
  const countEl = h("p", { class: "small muted", id: "gallery-count", "aria-live": "polite" }, "Loading…");

  const panel = h("aside", { class: "card filters", "aria-label": "Filters" },
    h("h3", {}, "Filter"),
    h("div", { class: "field" }, h("label", { for: "f-tag" }, "Image tag"), tagSel),
    h("div", { class: "field" }, h("label", { for: "f-review" }, "Patch review"), reviewSel),
    h("div", { class: "field" }, h("label", { for: "f-site" }, "Site"), siteInput, siteList),
    h("div", { class: "field" }, h("label", { for: "f-conf" }, "Model confidence"), confSel),
    h("div", { class: "field" }, h("label", { for: "f-name" }, "File name"), nameInput),
    h("h3", { style: { marginTop: "6px" } }, "Sort"),
    h("div", { class: "field" }, h("label", { for: "f-sort", class: "sr-only" }, "Sort by"), sortSel),
    countEl,
    h("hr"),
    h("div", { class: "shortcuts small" },
      h("kbd", {}, `1–${Math.min(9, classes.length)}`), "tag focused / selected",
      h("kbd", {}, "0"), "clear tag",
      h("kbd", {}, "Arrows"), "move",
      h("kbd", {}, "Space"), "select",
      h("kbd", {}, "Shift+Arrows"), "extend selection",
      h("kbd", {}, "Enter"), "review patches",
      h("kbd", {}, "Ctrl A"), "select all"),
  );

  // ---------- bulk bar
  const selInfo = h("span", { class: "small", id: "selection-info" }, "");
  const bulkButtons = classes.map((c) => h("button", { type: "button", class: "btn small", "data-bulk": String(c.index),
    onclick: () => tagImages(targets(true), c.index) },
  h("span", { class: "dot", style: { background: c.colour, width: "10px", height: "10px", borderRadius: "50%", display: "inline-block" } }),
  c.index < 9 ? h("kbd", {}, String(c.index + 1)) : null, c.name));
  const bulk = h("div", { class: "bulkbar", role: "toolbar", "aria-label": "Tag images" },
    h("strong", { class: "small" }, "Tag as"), bulkButtons,
    h("button", { type: "button", class: "btn small ghost", onclick: () => tagImages(targets(true), null) }, "Clear tag"),
    h("button", { type: "button", class: "btn small", id: "edit-metadata", onclick: async () => {
      const list = targets(true);
      if (!list.length) {
        toast("Select images first (click, Space, or Shift+arrows).");
        return;
      }
      if (await editMetadata(project, list)) {
        for (const el of pool.values()) delete el.dataset.sig;
        paint();
      }
    } }, "Site & position…"),
    h("span", { class: "spacer" }), selInfo, h("span", { class: "small muted" }, "Select:"),
    h("button", { type: "button", class: "btn small ghost", id: "select-all", "aria-label": "Select all images", onclick: () => { for (const it of view) selected.add(it.id); paint(); } }, "All"),
    h("button", { type: "button", class: "btn small ghost", id: "select-none", "aria-label": "Clear the selection", onclick: () => { selected.clear(); paint(); } }, "None"),
  );

  // ---------- virtual grid
  const inner = h("div", { class: "vgrid-inner" });
  const scroller = h("div", {
    class: "vgrid-scroller", id: "gallery-grid", tabindex: "0", role: "listbox", "aria-multiselectable": "true",
    "aria-label": "Images. Arrow keys move, number keys tag, Enter opens the review.",
  }, inner);
  const emptyEl = h("div", { class: "empty", hidden: true });
  const steps = h("ol", { class: "steps", "aria-label": "Survey workflow" });
  const legend = h("div", { class: "legend" });
  const servingLine = h("p", { class: "small muted", id: "gallery-serving" });

  // The review screen opens at the head of the review queue when there is one.
  const reviewLink = h("a", { class: "btn primary", href: `#/p/${project.id}/review`, id: "open-queue" }, "Review patches");
  reviewQueue(project.id).then((q) => {
    if (!q?.total) return;
    reviewLink.textContent = `Review queue · ${q.total}`;
    reviewLink.title = "Images the models are least sure about, label contradictions first";
  }).catch(() => {});
  root.append(
    h("div", { class: "page-head gallery-head" },
      h("div", { class: "grow" }, h("h1", {}, "Gallery"),
        h("p", {}, "Tag each photo with its main class; the models turn tags into patch maps.")),
      h("a", { class: "btn", href: `#/p/${project.id}/upload` }, "Upload more"),
      reviewLink),
    steps,
    h("div", { class: "gallery-layout" }, panel, h("div", {}, bulk, h("div", { class: "gallery-meta" }, legend, servingLine), emptyEl, scroller)),
  );

  /** Where the project stands: done steps in green, the next one highlighted. */
  async function drawSteps() {
    const versions = await modelVersions(project.id).catch(() => []);
    // The steps say where the project stands, whatever the filter shows.
    const unfiltered = !Object.values(filters).some(Boolean);
    const whole = unfiltered ? all : await loadImages(project.id).catch(() => all);
    const tagged = whole.filter((it) => it.label !== null && it.label !== undefined).length;
    const reviewed = whole.filter((it) => it.cells_reviewed > 0).length;
    const list = [
      ["Upload photos", whole.length > 0, `#/p/${project.id}/upload`],
      [`Tag each photo (keys 1–${Math.min(9, classes.length)})`, whole.length > 0 && tagged === whole.length, null],
      ["Press Train", versions.some((v) => v.status === "active"), `#/p/${project.id}/models`],
      ["Every photo predicted", conf.size > 0 && conf.size >= whole.length, `#/p/${project.id}/jobs`],
      ["Review patches", reviewed > 0, `#/p/${project.id}/review`],
      ["Cover report", false, `#/p/${project.id}/cover`],
    ];
    const current = list.findIndex(([, done]) => !done);
    clear(steps).append(...list.map(([text, done, href], i) =>
      h("li", { class: done ? "done" : i === current ? "current" : "", "aria-current": i === current ? "step" : null },
        h("span", { class: "n", "aria-hidden": "true" }, done ? "✓" : String(i + 1)),
        href ? h("a", { href }, text) : h("span", {}, text))));
  }

  let cols = 1;
  let tileW = MIN_TILE;
  let tileH = MIN_TILE;
  const pool = new Map(); // index -> tile element
  let frame = 0;

  function fitHeight() {
    // The grid fills the window below its own top edge, so the page itself never scrolls.
    const top = scroller.getBoundingClientRect().top + window.scrollY;
    scroller.style.height = `${Math.max(320, window.innerHeight - top - 12)}px`;
  }

  function layout() {
    fitHeight();
    const width = scroller.clientWidth - 4;
    cols = Math.max(1, Math.floor((width + GAP) / (MIN_TILE + GAP)));
    tileW = (width - GAP * (cols - 1)) / cols;
    tileH = Math.round(tileW * 0.72) + INFO_H;
    const rowsN = Math.ceil(view.length / cols);
    inner.style.height = `${Math.max(0, rowsN * (tileH + GAP) - GAP + 4)}px`;
    for (const el of pool.values()) {
      el.hidden = true;
      spare.push(el);
    }
    pool.clear();
    paint();
  }

  function schedule() {
    if (!frame) frame = requestAnimationFrame(() => { frame = 0; paint(); });
  }

  const spare = []; // recycled tiles: scrolling moves and refills nodes instead of rebuilding

  function paint() {
    const t0 = performance.now();
    const top = scroller.scrollTop;
    const height = scroller.clientHeight || 600;
    const rowH = tileH + GAP;
    const first = Math.max(0, Math.floor(top / rowH) - 2) * cols;
    const last = Math.min(view.length, (Math.ceil((top + height) / rowH) + 2) * cols);
    for (const [i, el] of pool) {
      if (i < first || i >= last || !view[i] || Number(el.dataset.id) !== view[i].id) {
        pool.delete(i);
        el.hidden = true;
        spare.push(el);
      }
    }
    for (let i = first; i < last; i++) {
      let el = pool.get(i);
      if (!el) {
        el = spare.pop() || newTile();
        place(el, view[i], i);
        pool.set(i, el);
      } else updateTile(el, view[i]);
      const sel = selected.has(view[i].id);
      if (el.classList.contains("selected") !== sel) {
        el.classList.toggle("selected", sel);
        el.setAttribute("aria-selected", String(sel));
      }
      if (el.classList.contains("focused") !== (i === focus)) el.classList.toggle("focused", i === focus);
    }
    const cur = view[focus];
    if (cur) scroller.setAttribute("aria-activedescendant", `tile-${cur.id}`);
    else scroller.removeAttribute("aria-activedescendant");
    selInfo.textContent = selected.size ? `${selected.size} selected` : "";
    perf.galleryPaintMs ??= [];
    const spent = perf.galleryPaintMs;
    spent.push(performance.now() - t0);
    if (spent.length > 1000) spent.splice(0, 500);
  }

  function newTile() {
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
    inner.append(el);
    return el;
  }

  function place(el, it, i) {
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
    updateTile(el, it);
  }

  function updateTile(el, it) {
    const label = it.label !== null && it.label !== undefined ? classes[it.label] : null;
    const c = conf.get(it.id);
    const sig = `${it.label}|${it.review_state}|${it.cells_reviewed}|${c}|${it.site}|${sharedNames.has(it.original_filename)}`;
    if (el.dataset.sig === sig) return;
    el.dataset.sig = sig;
    const r = el.refs;
    r.chipText.data = label ? label.name : "untagged";
    r.dot.hidden = !label;
    r.dot.style.background = label ? label.colour : "";
    r.chip.style.borderColor = label ? label.colour : "";
    r.chip.classList.toggle("muted", !label);
    const state = it.review_state || "none";
    const total = project.rows * project.cols;
    r.badge.className = `badge ${state === "reviewed" ? "ok" : state === "partly" ? "warn" : "neutral"}`;
    r.badge.title = `${REVIEW_LABEL[state]}: ${it.cells_reviewed} of ${total} cells`;
    r.badge.textContent = `${state === "reviewed" ? "✓ " : ""}${it.cells_reviewed}/${total}`;
    // Same-named files from different folders carry their folder, or they look alike.
    const where = it.folder && sharedNames.has(it.original_filename) ? `${it.folder}/` : "";
    r.fname.textContent = `${where}${it.original_filename}`;
    r.fname.title = it.folder ? `${it.folder}/${it.original_filename}` : it.original_filename;
    r.site.textContent = it.site || "";
    // Short either way: narrow tiles keep the site name readable beside it.
    r.conf.textContent = c !== undefined ? `conf ${fmtPct(c)}` : "conf –";
    r.conf.title = c === undefined ? "No prediction yet" : confModel ? `Confidence of ${confModel.label}` : "";
    el.setAttribute("aria-label", `${where}${it.original_filename}, ${label ? `tagged ${label.name}` : "untagged"}, ${REVIEW_LABEL[state]}`);
  }

  // ---------- data
  function listQuery() {
    const query = {};
    if (filters.tag === "unlabelled") query.unlabelled = true;
    else if (filters.tag !== "") query.label = filters.tag;
    if (filters.review) query.review = filters.review;
    if (filters.site) query.site = filters.site;
    if (filters.filename) query.filename = filters.filename;
    if (filters.confMax) query.uncertainty_min = (1 - Number(filters.confMax)).toFixed(2);
    return query;
  }

  async function reload() {
    const token = ++loadToken;
    doneLoading = false;
    sessionStorage.setItem(`seagrass.gallery.${project.id}`, JSON.stringify({ ...filters, sort: sortKey }));
    countEl.textContent = "Loading…";
    await loadImages(project.id, listQuery(), (items, done) => {
      if (token !== loadToken) return;
      all = items;
      doneLoading = done;
      apply();
    });
  }

  // Images an upload stored or tagged while the gallery is open: new ones are read by
  // the keyset cursor past the newest shown, tagged ones one by one. One read at a time;
  // what arrives meanwhile waits for the next.
  const changedIds = [];
  let merging = false;
  async function mergeChanged(ids) {
    changedIds.push(...ids);
    if (merging) return;
    merging = true;
    try {
      while (changedIds.length && doneLoading) {
        const token = loadToken;
        const batch = new Set(changedIds.splice(0));
        const known = new Map(all.map((it) => [it.id, it]));
        const newest = all.reduce((max, it) => Math.max(max, it.id), 0);
        const [added, reread] = await Promise.all([
          [...batch].some((id) => !known.has(id)) ? loadImages(project.id, listQuery(), () => {}, undefined, newest) : [],
          Promise.all([...batch].filter((id) => known.has(id)).map((id) => api.get(`/images/${id}`))),
        ]);
        if (token !== loadToken) continue; // the filters changed: the reload has them all
        for (const it of reread) Object.assign(known.get(it.id), { label: it.label, label_name: it.label_name });
        all = all.concat(added.filter((it) => !known.has(it.id)));
        apply();
      }
    } catch (err) {
      toast(`Gallery not refreshed: ${err.message}`, "warn");
    } finally {
      merging = false;
    }
  }
  const stopListening = onImagesChanged(project.id, mergeChanged);

  function apply() {
    const keepId = view[focus]?.id;
    const cmp = SORTS[sortKey]?.[1] || SORTS.upload[1];
    view = all.slice().sort((a, b) => cmp(a, b, conf));
    const idx = keepId !== undefined ? view.findIndex((it) => it.id === keepId) : -1;
    focus = idx >= 0 ? idx : Math.min(focus, Math.max(0, view.length - 1));
    const names = new Map();
    for (const it of all) names.set(it.original_filename, (names.get(it.original_filename) || 0) + 1);
    sharedNames = new Set([...names].filter(([, n]) => n > 1).map(([name]) => name));
    const sites = [...new Set(all.map((it) => it.site).filter(Boolean))].sort();
    clear(siteList).append(...sites.map((s) => h("option", { value: s })));
    refreshCount();
    emptyEl.hidden = view.length > 0;
    scroller.hidden = view.length === 0;
    if (!view.length) {
      clear(emptyEl).append(all.length === 0 && !Object.values(filters).some(Boolean)
        ? h("div", {}, h("h2", {}, "No images yet"), h("p", {}, "Upload a survey folder to start."),
          h("a", { class: "btn primary", href: `#/p/${project.id}/upload` }, "Upload images"))
        : h("div", {}, h("h2", {}, "No image matches these filters")));
    }
    if (doneLoading) {
      saveImageOrder(project.id, view.map((it) => it.id));
      drawSteps();
    }
    layout();
  }

  function refreshCount() {
    const tagged = all.filter((it) => it.label !== null && it.label !== undefined).length;
    countEl.textContent = `${view.length} image${view.length === 1 ? "" : "s"}${doneLoading ? "" : " so far…"} · ${tagged} tagged`;
  }

  function targets(preferSelection) {
    if (preferSelection && selected.size) return view.filter((it) => selected.has(it.id));
    const cur = view[focus];
    if (!cur) return [];
    if (selected.size > 1 && selected.has(cur.id)) return view.filter((it) => selected.has(it.id));
    return [cur];
  }

  async function tagImages(list, label) {
    if (!list.length) {
      toast("Select images first (click, Space, or Shift+arrows).");
      return false;
    }
    const before = list.map((it) => [it, it.label, it.label_name]);
    for (const it of list) {
      it.label = label;
      it.label_name = label === null ? null : classes[label].name;
    }
    paint();
    refreshCount();
    drawSteps();
    try {
      if (list.length === 1) {
        if (label === null) await api.del(`/images/${list[0].id}/label`);
        else await api.put(`/images/${list[0].id}/label`, { label });
      } else {
        await api.post(`/projects/${project.id}/image-labels`, { items: list.map((it) => ({ image_id: it.id, label })) });
      }
      if (list.length > 1) toast(`Tagged ${list.length} images as ${label === null ? "untagged" : classes[label].name}`, "ok");
      return true;
    } catch (err) {
      for (const [it, l, n] of before) {
        it.label = l;
        it.label_name = n;
      }
      paint();
      refreshCount();
      toast(`Tag not saved: ${err.message}`, "bad");
      return false;
    }
  }

  function moveFocus(to, extend = false) {
    if (!view.length) return;
    focus = Math.max(0, Math.min(view.length - 1, to));
    if (extend) {
      const [a, b] = [Math.min(anchor, focus), Math.max(anchor, focus)];
      for (let i = a; i <= b; i++) selected.add(view[i].id);
    } else anchor = focus;
    ensureVisible();
    paint();
  }

  function ensureVisible() {
    const rowH = tileH + GAP;
    const row = Math.floor(focus / cols);
    const top = row * rowH;
    if (top < scroller.scrollTop) scroller.scrollTop = top;
    else if (top + tileH > scroller.scrollTop + scroller.clientHeight) scroller.scrollTop = top + tileH - scroller.clientHeight + 4;
  }

  scroller.addEventListener("scroll", schedule, { passive: true });
  scroller.addEventListener("keydown", (e) => {
    if (isTyping(e)) return;
    const perPage = Math.max(1, Math.floor(scroller.clientHeight / (tileH + GAP))) * cols;
    const key = e.key;
    if (key === "ArrowRight") moveFocus(focus + 1, e.shiftKey);
    else if (key === "ArrowLeft") moveFocus(focus - 1, e.shiftKey);
    else if (key === "ArrowDown") moveFocus(focus + cols, e.shiftKey);
    else if (key === "ArrowUp") moveFocus(focus - cols, e.shiftKey);
    else if (key === "PageDown") moveFocus(focus + perPage, e.shiftKey);
    else if (key === "PageUp") moveFocus(focus - perPage, e.shiftKey);
    else if (key === "Home") moveFocus(0, e.shiftKey);
    else if (key === "End") moveFocus(view.length - 1, e.shiftKey);
    else if (key === " ") {
      const cur = view[focus];
      if (cur) {
        if (selected.has(cur.id)) selected.delete(cur.id);
        else selected.add(cur.id);
        anchor = focus;
        paint();
      }
    } else if (key === "Enter") {
      const cur = view[focus];
      if (cur) {
        saveImageOrder(project.id, view.map((it) => it.id));
        navigate(`/p/${project.id}/review/${cur.id}`);
      }
    } else if ((e.ctrlKey || e.metaKey) && key.toLowerCase() === "a") {
      for (const it of view) selected.add(it.id);
      paint();
    } else if (key === "Escape") {
      selected.clear();
      paint();
    } else if (/^[0-9]$/.test(key) && !e.ctrlKey && !e.metaKey && !e.altKey) {
      const label = key === "0" ? null : Number(key) - 1;
      if (label !== null && label >= classes.length) return;
      const list = targets(false);
      e.preventDefault();
      // Tagging one image moves on to the next at once (optimistic), so a reviewer can
      // type tags as fast as they can look; a failed save reverts and says so.
      if (list.length === 1) moveFocus(focus + 1);
      tagImages(list, label);
      return;
    } else return;
    e.preventDefault();
  });
  inner.addEventListener("click", (e) => {
    const el = e.target.closest(".tile");
    if (!el) return;
    const i = Number(el.dataset.index);
    const it = view[i];
    if (!it) return;
    if (e.shiftKey) {
      moveFocus(i, true);
    } else if (e.ctrlKey || e.metaKey || e.target.classList.contains("sel")) {
      if (selected.has(it.id)) selected.delete(it.id);
      else selected.add(it.id);
      focus = anchor = i;
      paint();
    } else {
      focus = anchor = i;
      paint();
    }
    scroller.focus({ preventScroll: true });
  });
  inner.addEventListener("dblclick", (e) => {
    const el = e.target.closest(".tile");
    if (!el) return;
    saveImageOrder(project.id, view.map((it) => it.id));
    navigate(`/p/${project.id}/review/${el.dataset.id}`);
  });

  const onFilter = () => {
    filters.tag = tagSel.value;
    filters.review = reviewSel.value;
    filters.site = siteInput.value.trim();
    filters.filename = nameInput.value.trim();
    filters.confMax = confSel.value;
    selected.clear();
    focus = 0;
    reload().catch((err) => toast(err.message, "bad"));
  };
  tagSel.addEventListener("change", onFilter);
  reviewSel.addEventListener("change", onFilter);
  confSel.addEventListener("change", onFilter);
  siteInput.addEventListener("change", onFilter);
  nameInput.addEventListener("input", debounce(onFilter, 300));
  sortSel.addEventListener("change", () => { sortKey = sortSel.value; apply(); });

  const ro = new ResizeObserver(() => layout());
  ro.observe(scroller);
  const onResize = () => layout();
  window.addEventListener("resize", onResize);

  // Legend: the classes and their keys.
  legend.append(...classes.map((c) => h("span", { class: "chip" }, h("span", { class: "dot", style: { background: c.colour } }), c.index < 9 ? `${c.index + 1} · ${c.name}` : c.name)));

  await reload();
  // Confidence comes from a second, slower read; the grid is usable before it lands.
  imageConfidence(project.id).then((res) => {
    conf = res.byImage;
    confModel = res.model;
    servingLine.textContent = res.model ? `Predictions by ${res.model.label}` : "No model serves this project yet: press Train on the Models screen.";
    drawSteps();
    if (sortKey === "uncertain") apply();
    else paint();
  }).catch(() => {});
  scroller.focus({ preventScroll: true });
  return () => {
    stopListening();
    window.removeEventListener("resize", onResize);
    ro.disconnect();
    loadToken++;
  };
}
