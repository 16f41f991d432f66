// Site, survey, transect, position, depth and time of one image or many, edited from the gallery. For many
// images an empty field leaves each image's value as it is.

import { api } from "./api.js";
import { h, dialog, toast } from "./ui.js";
import { plural } from "./words.js";

const FIELDS = [
  ["site", "Site", { type: "text", maxlength: 200 }],
  ["survey", "Survey (a visit: its date, 2026-03-14, or a name)", { type: "text", maxlength: 200 }],
  ["transect", "Transect", { type: "text", maxlength: 200 }],
  ["latitude", "Latitude (°, −90 to 90)", { type: "number", step: "any", min: -90, max: 90 }],
  ["longitude", "Longitude (°, −180 to 180)", { type: "number", step: "any", min: -180, max: 180 }],
  ["depth", "Depth (m)", { type: "number", step: "any", min: -12000, max: 12000 }],
  ["taken_at", "Taken at (UTC)", { type: "datetime-local", step: 1 }],
];

const localValue = (iso) => (iso ? new Date(iso).toISOString().slice(0, 19) : "");

/** The changed fields, or a message saying what is wrong. */
function readForm(inputs, one) {
  const out = {};
  for (const [key, label, spec] of FIELDS) {
    const raw = inputs[key].value.trim();
    if (raw === "") {
      if (one && inputs[key].dataset.was !== "") out[key] = null; // emptied: cleared
      continue;
    }
    if (spec.type === "number") {
      const n = Number(raw);
      if (!Number.isFinite(n) || n < spec.min || n > spec.max) return { error: `${label}: ${raw} is out of range` };
      out[key] = n;
    } else if (key === "taken_at") out[key] = `${raw.length === 16 ? `${raw}:00` : raw}Z`;
    else out[key] = raw;
    if (one && String(inputs[key].dataset.was) === raw) delete out[key];
  }
  return { values: out };
}

/**
 * Datalists of the project's sites and surveys for the site and survey fields, filled
 * when they load: picking a known name keeps a typo from starting a new site or survey.
 */
function knownNames(project, inputs) {
  const lists = { site: h("datalist", { id: "meta-site-names" }), survey: h("datalist", { id: "meta-survey-names" }) };
  inputs.site.setAttribute("list", lists.site.id);
  inputs.survey.setAttribute("list", lists.survey.id);
  const fill = (el, names) => el.append(...names.filter(Boolean).map((name) => h("option", { value: name })));
  // Suggestions only: without them the fields still take any name.
  api.get(`/projects/${project.id}/sites`).then((sites) => fill(lists.site, sites.map((s) => s.name))).catch(() => {});
  api.get(`/projects/${project.id}/surveys`).then((surveys) => fill(lists.survey, surveys.map((s) => s.name))).catch(() => {});
  return [lists.site, lists.survey];
}

/** Edit `list`'s metadata; resolves with the values written (or null when cancelled). */
export async function editMetadata(project, list) {
  const one = list.length === 1 ? list[0] : null;
  const inputs = {};
  const rows = FIELDS.map(([key, label, spec]) => {
    const was = one ? (key === "taken_at" ? localValue(one[key]) : one[key] ?? "") : "";
    inputs[key] = h("input", { id: `meta-${key}`, ...spec, value: String(was), placeholder: one ? "" : "unchanged", "data-was": String(was) });
    return h("div", { class: "field" }, h("label", { for: `meta-${key}` }, label), inputs[key]);
  });
  const choices = knownNames(project, inputs);
  const title = one ? `Metadata of ${one.original_filename}` : `Metadata of ${list.length} images`;
  const note = one ? "Empty a field to clear it." : "Fields left empty keep each image's own value.";
  for (;;) {
    const ok = await dialog({ title, body: [h("p", { class: "small muted" }, note), ...rows, ...choices],
      buttons: [{ label: "Cancel", value: false }, { label: "Save", value: true, primary: true }] });
    if (!ok) return null;
    const { values, error } = readForm(inputs, Boolean(one));
    if (error) {
      toast(error, "bad");
      continue;
    }
    if (!Object.keys(values).length) return null;
    try {
      if (one) await api.patch(`/images/${one.id}`, values);
      else await api.patch(`/projects/${project.id}/images`, { image_ids: list.map((it) => it.id), ...values });
    } catch (err) {
      toast(`Not saved: ${err.message}`, "bad");
      continue;
    }
    for (const it of list) Object.assign(it, values);
    toast(`Saved the metadata of ${plural(list.length, "image")}`, "ok");
    return values;
  }
}
