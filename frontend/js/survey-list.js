// The Surveys card: every visit with its date and image count, renamed and dated in one
// save (all rows or none, each refused row marked with why), added, deleted, and made
// from the photos' capture dates.

import { api } from "./api.js";
import { h, clear, dialog } from "./ui.js";
import { plural } from "./words.js";

/** The rows whose name or date differ from `surveys` as listed: {id, name?, date?}. */
export function surveyChanges(surveys, edited) {
  const out = [];
  for (const s of surveys) {
    const now = edited.get(s.id);
    if (!now) continue;
    const change = { id: s.id };
    if (now.name.trim() !== s.name) change.name = now.name.trim();
    if ((now.date || null) !== (s.date || null)) change.date = now.date || null;
    if (Object.keys(change).length > 1) out.push(change);
  }
  return out;
}

/** What a saved batch changed, in words: "'V1' is now 'March'; 'V2' is dated 2026-09-02". */
export function changesText(surveys, changes) {
  const byId = new Map(surveys.map((s) => [s.id, s]));
  return changes.map((c) => {
    const was = byId.get(c.id);
    const parts = [];
    if ("name" in c) parts.push(`is now “${c.name}”`);
    if ("date" in c) parts.push(c.date ? `is dated ${c.date}` : "has no date now");
    return `“${was.name}” ${parts.join(" and ")}`;
  }).join("; ");
}

function addForm(project, say, refresh) {
  const name = h("input", { type: "text", id: "survey-new-name", maxlength: 200, placeholder: "e.g. Spring 2026" });
  const date = h("input", { type: "date", id: "survey-new-date" });
  const form = h("form", { class: "row wrap survey-add", novalidate: true },
    h("div", { class: "field" }, h("label", { for: "survey-new-name" }, "New survey's name"), name),
    h("div", { class: "field" }, h("label", { for: "survey-new-date" }, "Its date (optional)"), date),
    h("button", { type: "submit", class: "btn" }, "Add survey"));
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    if (!name.value.trim()) {
      say("Give the new survey a name first (its date, such as 2026-03-14, is a good one).", "bad");
      name.focus();
      return;
    }
    try {
      const made = await api.post(`/projects/${project.id}/surveys`, { name: name.value.trim(), date: date.value || null });
      name.value = "";
      date.value = "";
      await refresh();
      say(`Added the survey “${made.name}”. It has no images yet: put images in it with the gallery's metadata editor or a metadata CSV.`, "ok");
    } catch (err) {
      say(`Survey not added: ${err.message}.`, "bad");
    }
  });
  return form;
}

function surveyRow(s, edited, editable, onDelete) {
  const now = { name: s.name, date: s.date || "" };
  edited.set(s.id, now);
  const problem = h("span", { class: "row-problem small", id: `survey-problem-${s.id}`, hidden: true });
  const name = h("input", { type: "text", value: s.name, maxlength: 200, disabled: !editable, "aria-label": `Name of survey ${s.name}`,
    "aria-describedby": problem.id, oninput: (e) => { now.name = e.target.value; } });
  const date = h("input", { type: "date", value: s.date || "", disabled: !editable, "aria-label": `Date of survey ${s.name}`,
    "aria-describedby": problem.id, oninput: (e) => { now.date = e.target.value; } });
  const del = editable ? h("button", { type: "button", class: "btn ghost small danger", "aria-label": `Delete survey ${s.name}`, onclick: () => onDelete(s) }, "Delete") : null;
  return h("tr", { "data-survey": String(s.id) },
    h("td", { class: "wide" }, name, problem), h("td", {}, date),
    h("td", { class: "num", "data-label": "Images" }, String(s.images)), h("td", {}, del));
}

/** The card and draw(surveys); `say(text, kind)` writes the screen's status line. */
export function surveysCard(project, { editable, say, refresh }) {
  const body = h("div");
  let surveys = [];
  let edited = new Map();
  const save = h("button", { type: "button", class: "btn primary", id: "surveys-save", disabled: !editable }, "Save survey changes");
  const byDate = h("button", { type: "button", class: "btn", id: "surveys-by-date", disabled: !editable }, "Make surveys from photo dates");
  const markProblems = (errors, sent) => {
    for (const el of body.querySelectorAll(".row-problem")) el.hidden = true;
    for (const e of errors || []) {
      const id = e.id ?? sent[e.row - 1]?.id;
      const el = body.querySelector(`#survey-problem-${id}`);
      if (el) {
        el.textContent = e.problem;
        el.hidden = false;
      }
    }
  };
  save.addEventListener("click", async () => {
    const changes = surveyChanges(surveys, edited);
    if (!changes.length) {
      say("Nothing to save: no survey's name or date was changed.", "");
      return;
    }
    save.disabled = true;
    try {
      await api.patch(`/projects/${project.id}/surveys`, { surveys: changes });
      const text = changesText(surveys, changes);
      await refresh();
      say(`Saved ${plural(changes.length, "survey")}: ${text}. The cover report and its trends use the new names and dates.`, "ok");
    } catch (err) {
      markProblems(err.problem?.errors, changes);
      const n = err.problem?.errors?.length || 0;
      say(n ? `Nothing was saved: ${plural(n, "row")} need${n === 1 ? "s" : ""} fixing (marked in red below). Correct them and save again.` : `Nothing was saved: ${err.message}.`, "bad");
    } finally {
      save.disabled = !editable;
    }
  });
  byDate.addEventListener("click", async () => {
    try {
      const out = await api.post(`/projects/${project.id}/surveys/by-date`, {});
      await refresh();
      say(out.moved
        ? `Put ${plural(out.moved, "image")} without a survey into the survey of the day it was taken: ${out.surveys.map((s) => s.name).join(", ")}. Rename those surveys below if a visit spanned two days.`
        : "No image without a survey has a capture time (from the camera or a metadata CSV), so nothing moved. Set their survey in the gallery's metadata editor.", out.moved ? "ok" : "");
    } catch (err) {
      say(`Surveys not made: ${err.message}.`, "bad");
    }
  });
  const onDelete = async (s) => {
    const ok = await dialog({ title: `Delete the survey “${s.name}”?`,
      body: h("p", {}, s.images ? `Its ${plural(s.images, "image")} stay in the project, in no survey, and leave this survey's rows in the cover report.` : "It has no images."),
      buttons: [{ label: "Keep it", value: false }, { label: "Delete survey", value: true, danger: true }] });
    if (!ok) return;
    try {
      await api.del(`/projects/${project.id}/surveys/${s.id}`);
      await refresh();
      say(`Deleted the survey “${s.name}”.${s.images ? ` Its ${plural(s.images, "image")} are now in no survey (listed under “Not placed yet”).` : ""}`, "ok");
    } catch (err) {
      say(`Survey not deleted: ${err.message}.`, "bad");
    }
  };
  const card = h("section", { class: "card", "aria-labelledby": "sec-surveys", id: "surveys-card" },
    h("h2", { id: "sec-surveys" }, "Surveys"),
    h("p", { class: "small muted" }, "A survey is one visit to your sites, named by its date or a name of your own. Dated surveys are shown in date order; the cover report draws trends in this order."),
    body);
  const draw = (list) => {
    surveys = list;
    edited = new Map();
    clear(body);
    if (!list.length) body.append(h("div", { class: "empty", id: "surveys-empty" }, editable
      ? "No surveys yet. Add one below, make them from the photos' capture dates, or give images a survey in the gallery (“Site & survey…”) or a metadata CSV."
      : "No surveys yet. An annotator gives images a survey in the gallery or with a metadata CSV."));
    else {
      body.append(h("div", { class: "chart-scroll", tabindex: 0, role: "region", "aria-label": "Surveys (scrolls sideways)" },
        h("table", { class: "data stack-table", id: "survey-list" },
          h("thead", {}, h("tr", {}, h("th", { scope: "col" }, "Name"), h("th", { scope: "col" }, "Date"),
            h("th", { scope: "col", class: "num" }, "Images"), h("th", { scope: "col" }, h("span", { class: "sr-only" }, "Actions")))),
          h("tbody", {}, list.map((s) => surveyRow(s, edited, editable, onDelete))))));
    }
    if (editable) body.append(h("div", { class: "row", style: { marginTop: "12px" } }, list.length ? save : null, byDate), addForm(project, say, refresh));
  };
  return { card, draw };
}
