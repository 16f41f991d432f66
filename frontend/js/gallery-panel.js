// The gallery's panels: the filter and sort card, the bulk tagging bar and the workflow
// steps. Buttons call the screen `s` (gallery.js).

import { h, clear } from "./ui.js";
import { REVIEW_LABEL, SORTS } from "./gallery-state.js";

/** The filter and sort card, its controls set to `filters` and `sortKey`. */
export function buildFilters(classes, filters, sortKey) {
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
  const countEl = h("p", { class: "small muted gallery-count", id: "gallery-count", "aria-live": "polite" }, "Loading…");
  // At phone width the card folds to one line (a toggle and the count), so the photos
  // start near the top.
  const body = h("div", { class: "filters-body", id: "filters-body" });
  const toggle = h("button", { type: "button", class: "btn small filters-toggle", id: "filters-toggle",
    "aria-expanded": "false", "aria-controls": "filters-body", onclick: () => {
      const open = panel.classList.toggle("open");
      toggle.setAttribute("aria-expanded", String(open));
    } }, "Filter and sort");
  const panel = h("aside", { class: "card filters", "aria-label": "Filters" }, toggle, countEl, body);
  body.append(
    h("h3", {}, "Filter"),
    h("div", { class: "field" }, h("label", { for: "f-tag" }, "Image tag"), tagSel),
    h("div", { class: "field" }, h("label", { for: "f-review" }, "Patch review"), reviewSel),
    h("div", { class: "field" }, h("label", { for: "f-site" }, "Site"), siteInput, siteList),
    h("div", { class: "field" }, h("label", { for: "f-conf" }, "Model confidence"), confSel),
    h("div", { class: "field" }, h("label", { for: "f-name" }, "File name"), nameInput),
    h("h3", { style: { marginTop: "6px" } }, "Sort"),
    h("div", { class: "field" }, h("label", { for: "f-sort", class: "sr-only" }, "Sort by"), sortSel),
    h("hr", { class: "keyboard-help" }),
    h("div", { class: "shortcuts small keyboard-help" },
      h("kbd", {}, `1–${Math.min(9, classes.length)}`), "tag focused / selected",
      h("kbd", {}, "0"), "clear tag",
      h("kbd", {}, "Arrows"), "move",
      h("kbd", {}, "Space"), "select",
      h("kbd", {}, "Shift+Arrows"), "extend selection",
      h("kbd", {}, "Enter"), "review patches",
      h("kbd", {}, "Ctrl A"), "select all"),
  );
  return { panel, tagSel, reviewSel, siteInput, siteList, nameInput, confSel, sortSel, countEl };
}

/** The bar that tags the selection (or the focused image) and edits its metadata. */
export function buildBulkBar(s, classes) {
  const selInfo = h("span", { class: "small", id: "selection-info" }, "");
  const bulkButtons = classes.map((c) => h("button", { type: "button", class: "btn small", "data-bulk": String(c.index),
    onclick: () => s.tagImages(s.selection.targets(s.view, true), c.index) },
  h("span", { class: "dot", style: { background: c.colour, width: "10px", height: "10px", borderRadius: "50%", display: "inline-block" } }),
  c.index < 9 ? h("kbd", {}, String(c.index + 1)) : null, c.name));
  const bulk = h("div", { class: "bulkbar", role: "toolbar", "aria-label": "Tag images" },
    h("strong", { class: "small" }, "Tag as"), bulkButtons,
    h("button", { type: "button", class: "btn small ghost", onclick: () => s.tagImages(s.selection.targets(s.view, true), null) }, "Clear tag"),
    h("button", { type: "button", class: "btn small", id: "edit-metadata", onclick: () => s.editSelected() }, "Site & survey…"),
    h("span", { class: "spacer" }), selInfo, h("span", { class: "small muted" }, "Select:"),
    h("button", { type: "button", class: "btn small ghost", id: "select-all", "aria-label": "Select all images", onclick: () => { s.selection.selectAll(s.view); s.grid.paint(); } }, "All"),
    h("button", { type: "button", class: "btn small ghost", id: "select-none", "aria-label": "Clear the selection", onclick: () => { s.selection.selected.clear(); s.grid.paint(); } }, "None"),
  );
  return { bulk, selInfo };
}

/** Draw the workflow steps: done ones ticked, the next step (next-step.js) marked current. */
export function drawSteps(stepsEl, { list, current }) {
  clear(stepsEl).append(...list.map(([text, done, href], i) =>
    h("li", { class: done ? "done" : i === current ? "current" : "", "aria-current": i === current ? "step" : null },
      h("span", { class: "n", "aria-hidden": "true" }, done ? "✓" : String(i + 1)),
      href ? h("a", { href }, text) : h("span", {}, text))));
}
