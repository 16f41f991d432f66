// The Cover settings card: whether the report gives cover classes beside percent cover
// and on which scale (the default 0-5 ... 75-100 %, another well-known one, or edges of
// the project's own), and the project's named groups of classes (their summed cover is
// reported too), checked in plain words before saving; a save says what changed.

import { api } from "./api.js";
import { h, clear } from "./ui.js";
import { invalidateProject } from "./state.js";
import { classNames, parseEdges, scaleOf, scaleText } from "./cover-scale.js";

const members = (list) => list.join(" + ");

/** The first problem of `groups` ([{name, members}]) in words, or "". */
export function groupProblem(groups, classNames, limits) {
  if (groups.length > limits.max_groups) return `A project can name at most ${limits.max_groups} groups; remove ${groups.length - limits.max_groups}.`;
  const seen = new Set();
  for (const [i, g] of groups.entries()) {
    const name = g.name.trim();
    if (!name) return `Group ${i + 1} needs a name, such as “Strap-leaved”.`;
    if (name.length > limits.max_group_name) return `The name of group ${i + 1} is longer than ${limits.max_group_name} characters.`;
    if (classNames.includes(name) || name === limits.all_seagrass) {
      return `“${name}” is already ${name === limits.all_seagrass ? "the group every report gives" : "a class's name"}; give group ${i + 1} a name of its own.`;
    }
    if (seen.has(name)) return `Two groups are called “${name}”; give each its own name.`;
    seen.add(name);
    if (!g.members.length) return `The group “${name}” has no classes: tick at least one class in it.`;
  }
  return "";
}

const sameEdges = (a, b) => (a || []).join(",") === (b || []).join(",");

/** What a save changes, in words (before and after: {cover_classes, cover_class_bounds,
 * class_groups}); `limits` (ui-config's `cover`) names the scales. */
export function settingsChangeText(before, after, limits) {
  const out = [];
  if (before.cover_classes !== after.cover_classes) {
    out.push(after.cover_classes ? "the report now gives each figure's cover class" : "the report no longer gives cover classes");
  }
  if (!sameEdges(before.cover_class_bounds, after.cover_class_bounds)) {
    out.push(`cover classes are now on ${scaleText(after.cover_class_bounds, limits)}`);
  }
  const was = before.class_groups || {};
  const now = after.class_groups || {};
  for (const [name, list] of Object.entries(now)) {
    if (!(name in was)) out.push(`adds the group “${name}” (${members(list)})`);
    else if (members(was[name]) !== members(list)) out.push(`“${name}” now sums ${members(list)}`);
  }
  for (const name of Object.keys(was)) if (!(name in now)) out.push(`drops the group “${name}”`);
  return out.join("; ");
}

function groupRow(group, i, classNames, editable, onRemove) {
  const name = h("input", { type: "text", value: group.name, maxlength: 120, disabled: !editable, id: `group-name-${i}`,
    oninput: (e) => { group.name = e.target.value; } });
  const boxes = classNames.map((c, k) => h("label", { class: "chip group-member" },
    h("input", { type: "checkbox", checked: group.members.includes(c), disabled: !editable, id: `group-${i}-class-${k}`,
      onchange: (e) => {
        group.members = classNames.filter((n) => (n === c ? e.target.checked : group.members.includes(n)));
      } }), ` ${c}`));
  return h("fieldset", { class: "group-row", "data-group": String(i) },
    h("legend", { class: "sr-only" }, `Group ${i + 1}`),
    h("div", { class: "field" }, h("label", { for: `group-name-${i}` }, `Group ${i + 1} name`), name),
    h("div", { class: "group-members", role: "group", "aria-label": `Classes in group ${i + 1}` }, boxes),
    editable ? h("button", { type: "button", class: "btn ghost small danger", "aria-label": `Remove group ${i + 1}`, onclick: onRemove }, "Remove group") : null);
}

/** The scale chooser: a radio per well-known scale and one for edges of one's own.
 * `state` is {key, edges}; returns the fieldset. */
function scaleChooser(limits, state, editable) {
  const own = h("input", { type: "text", id: "cover-edges", value: state.edges, placeholder: limits.example, disabled: !editable,
    inputmode: "decimal", "aria-describedby": "cover-edges-help", oninput: (e) => { state.edges = e.target.value; pick("own"); } });
  const radios = [];
  const pick = (key) => {
    state.key = key;
    for (const r of radios) r.checked = r.value === key;
  };
  const option = (key, label, detail) => {
    const radio = h("input", { type: "radio", name: "cover-scale", value: key, id: `cover-scale-${key}`, checked: state.key === key,
      disabled: !editable, onchange: () => pick(key) });
    radios.push(radio);
    return h("label", { class: "row small", style: { gap: "8px", alignItems: "flex-start" } }, radio,
      h("span", { style: { fontWeight: 400 } }, h("b", {}, label), detail));
  };
  return h("fieldset", { class: "cover-scale", id: "cover-scale" },
    h("legend", {}, "Cover-class scale"),
    ...limits.scales.map((s) => option(s.key, s.key === "default" ? `${s.name} (the default)` : s.name, `: ${s.classes.join(", ")} %; ${s.note}.`)),
    option("own", "Edges of your own", ` in percent, from ${limits.lowest_edge} to ${limits.highest_edge}, increasing, ${limits.min_bins} to ${limits.max_bins} classes:`),
    h("div", { class: "field" }, h("label", { for: "cover-edges", class: "sr-only" }, "Class edges, percent"), own,
      h("span", { class: "small muted", id: "cover-edges-help" }, `For example “${limits.example}” gives the classes ${classNames(parseEdges(limits.example, limits).bounds).join(", ")} %.`)));
}

/** The card; `limits` is ui-config's `cover`; `say(text, kind)` writes the status line. */
export function coverSettingsCard(project, limits, { editable, say }) {
  const classNames = project.classList.map((c) => c.name);
  const savedOf = (p) => ({ cover_classes: Boolean(p.cover_classes), cover_class_bounds: p.cover_class_bounds || null, class_groups: p.class_groups || null });
  let saved = savedOf(project);
  let groups = [];
  let coverClasses = saved.cover_classes;
  const scale = { key: "default", edges: "" };
  const list = h("div", { id: "group-list" });
  const reset = () => {
    coverClasses = saved.cover_classes;
    const known = scaleOf(saved.cover_class_bounds, limits);
    scale.key = known ? known.key : "own";
    scale.edges = known ? "" : saved.cover_class_bounds.join(", ");
    groups = Object.entries(saved.class_groups || {}).map(([name, m]) => ({ name, members: [...m] }));
  };
  const drawGroups = () => {
    clear(list);
    if (!groups.length) list.append(h("p", { class: "small muted", id: "groups-empty" }, editable ? "No groups of your own yet. Add one to report, say, strap-leaved and rounded seagrasses together." : "No groups of your own yet."));
    groups.forEach((g, i) => {
      list.append(groupRow(g, i, classNames, editable, () => { groups.splice(i, 1); drawGroups(); }));
    });
  };
  reset();
  const check = h("input", { type: "checkbox", id: "cover-classes", checked: coverClasses, disabled: !editable,
    onchange: (e) => { coverClasses = e.target.checked; } });
  const add = h("button", { type: "button", class: "btn small", id: "group-add", onclick: () => {
    groups.push({ name: "", members: [] });
    drawGroups();
    list.querySelector(".group-row:last-child input[type=text]")?.focus();
  } }, "Add group");
  const save = h("button", { type: "button", class: "btn primary", id: "cover-settings-save" }, "Save cover settings");
  save.addEventListener("click", async () => {
    const typed = scale.key === "own" ? parseEdges(scale.edges, limits) : null;
    const problem = typed?.problem || groupProblem(groups, classNames, limits);
    if (problem) {
      say(`Not saved: ${problem}`, "bad");
      return;
    }
    const chosen = typed ? typed.bounds : limits.scales.find((s) => s.key === scale.key).bounds;
    const body = { cover_classes: coverClasses,
      cover_class_bounds: scaleOf(chosen, limits)?.key === "default" ? null : chosen,
      class_groups: groups.length ? Object.fromEntries(groups.map((g) => [g.name.trim(), g.members])) : null };
    const text = settingsChangeText(saved, body, limits);
    if (!text) {
      say("Nothing to save: the cover settings are as they were.", "");
      return;
    }
    save.disabled = true;
    try {
      const out = await api.patch(`/projects/${project.id}`, body);
      saved = savedOf(out);
      Object.assign(project, saved);
      invalidateProject();
      reset();
      drawScale();
      drawGroups();
      say(`Saved the cover settings: ${text}. Open the cover report to see it.`, "ok");
    } catch (err) {
      say(`Not saved: ${err.message}.`, "bad");
    } finally {
      save.disabled = false;
    }
  });
  const scaleBox = h("div", { id: "cover-scale-box" });
  const drawScale = () => {
    clear(scaleBox);
    scaleBox.append(scaleChooser(limits, scale, editable));
  };
  drawScale();
  drawGroups();
  return h("section", { class: "card", "aria-labelledby": "sec-cover-settings", id: "cover-settings" },
    h("h2", { id: "sec-cover-settings" }, "Cover settings"),
    editable ? null : h("p", { class: "notice small", id: "cover-settings-readonly" }, "Only a project admin changes these settings; ask one of them if the report should group classes otherwise."),
    h("label", { class: "row small", style: { gap: "8px", alignItems: "flex-start" } }, check,
      h("span", { style: { fontWeight: 400 } }, h("b", {}, "Report cover classes"), " beside percent cover, on the scale chosen below. Each mean in the report and its CSVs then also names its class.")),
    scaleBox,
    h("h3", {}, "Groups of classes"),
    h("p", { class: "small muted" }, `The report gives the summed cover of each group. “${limits.all_seagrass}” (every class but ${classNames[0]}) is always given.`),
    list,
    editable ? h("div", { class: "row", style: { marginTop: "12px" } }, add, h("span", { class: "spacer" }), save) : null);
}
