// Point annotations as cell labels: a CoralNet annotation export or a points CSV
// (image, x, y, label) for photos already in the project. The file is read first
// (nothing stored) and the dialog shows each label code with its point count and the
// class it will become (remembered from the last import, else the class of the same
// name, else skip), and every row that cannot be used. Importing stores the good
// rows' cells as reviewed cells and reports conflicts, ties and what was left out.

import { request } from "./api.js";
import { h, clear, toast, dialog } from "./ui.js";

const SKIP = "skip";
const UNCLASSIFIED = "Unclassified";
const SHOWN_PROBLEMS = 200;

const count = (n, word) => `${n.toLocaleString()} ${word}${n === 1 ? "" : "s"}`;

/** The Upload screen's card that starts a point import. */
export function pointImportCard(project) {
  const canImport = project.role === "admin" || project.role === "annotator";
  const input = h("input", { type: "file", accept: ".csv,.txt,.tsv,text/csv", id: "points-input", class: "sr-only", tabindex: "-1",
    "aria-label": "Point annotations file", onchange: () => { const file = input.files?.[0]; input.value = ""; if (file) openPointImport(project, file); } });
  return h("section", { class: "card", style: { marginTop: "16px" }, "aria-labelledby": "points-title", id: "points-card" },
    h("h2", { id: "points-title" }, "Point annotations (optional)"),
    h("p", { class: "muted small" },
      "Already annotated these photos in CoralNet? Import its annotation export (",
      h("code", {}, "Name, Row, Column, Label"), ") or a points CSV (", h("code", {}, "image, x, y, label"),
      ", in pixels or 0–1 fractions). Each point labels the grid cell it falls in; you choose which class each label code becomes before anything is stored."),
    h("div", { class: "row" },
      h("button", { class: "btn small", type: "button", id: "import-points", disabled: !canImport,
        title: canImport ? "" : "Viewers cannot import labels", onclick: () => input.click() }, "Import points…"),
      input));
}

function form(file, mapping) {
  const data = new FormData();
  data.append("file", file, file.name);
  if (mapping) data.append("mapping", JSON.stringify(mapping));
  return data;
}

async function post(project, path, file, { mapping, query } = {}) {
  return request("POST", `/projects/${project.id}/point-imports${path}`, { body: form(file, mapping), query });
}

/** Read ``file`` against the project and show the mapping dialog. */
export async function openPointImport(project, file) {
  const busy = toast(`Reading ${file.name}…`, "");
  let preview;
  try {
    preview = await post(project, "/preview", file);
  } catch (err) {
    toast(`${file.name} could not be read: ${err.message}`, "bad", { sticky: true });
    return null;
  } finally {
    busy?.remove();
  }
  return mappingDialog(project, file, preview);
}

function targets(preview) {
  return [...preview.classes, ...(preview.unclassified_allowed ? [UNCLASSIFIED] : []), SKIP];
}

function codeRow(code, options) {
  const select = h("select", { "data-code": code.code, "aria-label": `Class for label code ${code.code}` },
    options.map((name) => h("option", { value: name, selected: name === code.label_name }, name === SKIP ? "skip (leave out)" : name)));
  return h("tr", {},
    h("td", { class: "mono" }, code.code),
    h("td", { class: "num" }, code.points.toLocaleString()),
    h("td", {}, select),
    h("td", { class: "small muted" }, code.remembered ? "as last time" : code.label_name === SKIP ? "no class of this name" : "same name"));
}

function problemList(problems, total, kinds, id, verb = "will be left out") {
  if (!total) return null;
  const more = total > problems.length ? ` (the first ${problems.length} are listed)` : "";
  const summary = Object.entries(kinds).map(([kind, n]) => `${kind}: ${n.toLocaleString()}`).join(" · ");
  return h("details", { id, open: total <= 20 },
    h("summary", {}, `${count(total, "row")} ${verb}${more}: ${summary}`),
    h("table", { class: "data small" },
      h("thead", {}, h("tr", {}, h("th", { class: "num" }, "Line"), h("th", {}, "Image"), h("th", {}, "Why"))),
      h("tbody", {}, problems.slice(0, SHOWN_PROBLEMS).map((p) =>
        h("tr", {}, h("td", { class: "num" }, String(p.line)), h("td", {}, p.image || "–"), h("td", {}, p.problem))))));
}

function describe(preview) {
  const what = preview.format === "coralnet" ? "CoralNet annotation export" : `points CSV (coordinates read as ${preview.coordinates === "fraction" ? "fractions of the image size" : "pixels"})`;
  return `${preview.filename}: a ${what} with ${count(preview.rows, "row")}. ${count(preview.points, "point")} ${preview.points === 1 ? "falls" : "fall"} on ${count(preview.images, "image")} of this project.`;
}

async function mappingDialog(project, file, preview) {
  const options = targets(preview);
  const body = h("div", { id: "point-mapping" });
  const replace = h("input", { type: "checkbox", id: "replace-reviewed" });
  const draw = () => {
    clear(body);
    body.append(
      h("p", { id: "points-summary" }, describe(preview)),
      preview.ignored_columns.length ? h("p", { class: "small muted" }, `Ignored columns: ${preview.ignored_columns.join(", ")}.`) : null,
      preview.codes.length
        ? h("table", { class: "data", id: "code-table" },
          h("thead", {}, h("tr", {}, h("th", {}, "Label code"), h("th", { class: "num" }, "Points"), h("th", {}, "Becomes"), h("th", {}, ""))),
          h("tbody", {}, preview.codes.map((code) => codeRow(code, options))))
        : h("p", { class: "notice" }, "No point of this file falls on a photo of this project. Upload the photos first, with the same file names, then import the points again."),
      problemList(preview.problems, preview.problems_total, preview.problem_kinds, "point-problems"),
      h("label", { class: "small row", style: { marginTop: "10px" } }, replace,
        "Replace cells a reviewer already labelled (otherwise they stay as they are)"),
      h("p", { class: "small muted" }, "A cell with several points takes the label most of them have; ties are left unlabelled and listed after the import. Your choices are remembered for this project's next import."),
    );
  };
  draw();
  const chosen = () => Object.fromEntries([...body.querySelectorAll("select[data-code]")].map((s) => [s.dataset.code, s.value === SKIP ? null : s.value]));
  const pending = dialog({
    title: "Import point annotations",
    body,
    wide: true,
    buttons: [
      { label: "Cancel", value: null },
      { label: "Import", primary: true, value: () => ({ mapping: chosen(), replace: replace.checked }) },
    ],
  });
  // The button says how many points will label cells with the mapping as it stands.
  const importButton = document.querySelector("dialog[open] .dlg-foot .btn.primary");
  const points = Object.fromEntries(preview.codes.map((c) => [c.code, c.points]));
  const update = () => {
    const used = Object.entries(chosen()).reduce((sum, [code, target]) => sum + (target === null ? 0 : points[code]), 0);
    if (!importButton) return;
    importButton.disabled = used === 0;
    importButton.textContent = used ? `Import ${count(used, "point")}` : "Choose a class for a label code first";
  };
  body.addEventListener("change", update);
  update();
  const result = await pending;
  if (!result) {
    toast("Nothing was imported.", "");
    return null;
  }
  const busy = toast(`Importing ${file.name}…`, "");
  try {
    const query = { replace_reviewed: result.replace ? "true" : undefined, coordinates: preview.format === "points" ? preview.coordinates : undefined };
    const report = await post(project, "", file, { mapping: result.mapping, query });
    busy?.remove();
    await resultDialog(report);
    return report;
  } catch (err) {
    toast(`The import failed and nothing was stored: ${err.message}`, "bad", { sticky: true });
    return null;
  } finally {
    busy?.remove();
  }
}

function cellNotes(notes, total, title, id, what) {
  if (!total) return null;
  return h("details", { id, open: total <= 20 },
    h("summary", {}, `${count(total, "cell")} ${title}`),
    h("table", { class: "data small" },
      h("thead", {}, h("tr", {}, h("th", {}, "Image"), h("th", {}, "Cell"), h("th", {}, "Points"), h("th", {}, what))),
      h("tbody", {}, notes.slice(0, SHOWN_PROBLEMS).map((n) => h("tr", {},
        h("td", {}, n.image), h("td", {}, `row ${n.row + 1}, column ${n.col + 1}`),
        h("td", {}, Object.entries(n.votes).map(([k, v]) => `${k} ${v}`).join(", ")),
        h("td", {}, n.label ?? "left unlabelled"))))));
}

function resultDialog(report) {
  const kept = report.cells_kept ? ` ${report.cells_kept === 1 ? "1 cell a reviewer had labelled was" : `${report.cells_kept.toLocaleString()} cells a reviewer had labelled were`} kept.` : "";
  const same = report.cells_unchanged ? ` ${report.cells_unchanged.toLocaleString()} already had that label.` : "";
  const trained = Object.keys(report.trainings_started || {}).length ? " Retraining has started under the project's policy." : "";
  return dialog({
    title: report.cells_stored ? "Points imported" : "No cells changed",
    wide: true,
    body: h("div", { id: "point-result" },
      h("p", { id: "point-result-summary" },
        `${count(report.cells_stored, "cell")} on ${count(report.images_changed, "image")} now carry the imported labels, from ${count(report.points_used, "point")}.${same}${kept}${trained}`),
      h("p", { class: "small muted" }, "Imported cells count as reviewed: Review shows them as done, and the next training (Models, Train) learns from them."),
      cellNotes(report.conflicts, report.conflicts_total, "whose points disagreed (the label most of them have was stored)", "point-conflicts", "Stored"),
      cellNotes(report.ties, report.ties_total, "with a tie between labels (left unlabelled: label them in Review)", "point-ties", "Stored"),
      problemList(report.problems, report.problems_total, report.problem_kinds, "point-result-problems", "were left out")),
  });
}
