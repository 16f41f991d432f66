// Models: the registry's versions with status, training data and metrics (per-class
// table and a confusion-matrix heat map), promote, roll back, evaluate, ensemble, and
// download a version as ONNX.

import { api, ApiError } from "./api.js";
import { h, svg, clear, toast, confirmRun, fmtTime, fmtNum, stateBadge } from "./ui.js";
import { heat } from "./palette.js";
import { actionsPanel } from "./actions.js";
import { modelKinds, kindTitle, modelVersions } from "./data.js";
import { navigate } from "./state.js";
import { confidenceText } from "./confidence.js";
import { policyPanel, heldOutCard, clipConfusionCard } from "./loop.js";
import { promoteVersion, evaluateVersion, rollBackVersion, downloadOnnx } from "./models-actions.js";
import { plural } from "./words.js";

export async function render(root, ctx) {
  const project = ctx.project;
  const classes = project.classList;
  const isAdmin = project.role === "admin";
  const kinds = await modelKinds().catch(() => ({})); // unnamed kinds show their ids
  const title = (kind) => kindTitle(kinds, kind);
  // A combination of other versions (no file of its own); its members say so too.
  const isEnsemble = (v) => kinds[v.kind]?.artefact === "ensemble" || Boolean(v.components?.length);
  let versions = [];
  let current = null;
  const listEl = h("div", { id: "version-list", role: "list" });
  const detailEl = h("div", { id: "version-detail" });
  const loopEl = h("div", { class: "loop-layout", style: { marginTop: "16px" } });

  root.append(
    h("div", { class: "page-head" },
      h("div", { class: "grow" }, h("h1", {}, "Models"),
        h("p", {}, "Every trained version, what it learned from and how well it scores on reviewed cells it never saw.")),
      h("button", { class: "btn", type: "button", id: "make-ensemble", onclick: makeEnsemble }, "Combine into ensemble…")),
    await actionsPanel(project),
    h("div", { class: "models-layout", style: { marginTop: "16px" } },
      h("section", { class: "card", "aria-labelledby": "v-title" }, h("h2", { id: "v-title" }, "Versions"), listEl),
      detailEl),
    loopEl,
  );
  // The loop's panels load beside the versions; neither blocks the other.
  Promise.all([policyPanel(project), clipConfusionCard(project, heatmap)])
    .then(([policy, clip]) => { if (ctx.isCurrent()) loopEl.append(policy, clip); })
    .catch((err) => toast(err.message, "bad"));

  async function load(selectId) {
    versions = await modelVersions(project.id, { fresh: true });
    versions.sort((a, b) => b.id - a.id);
    clear(listEl);
    if (!versions.length) {
      listEl.append(h("div", { class: "empty", role: "listitem" }, "No models yet: Train above makes the first one from the tagged photos."));
      clear(detailEl);
      return;
    }
    for (const v of versions) {
      const f1 = headline(v.metrics);
      listEl.append(h("button", {
        type: "button", class: "version", role: "listitem", "data-version": String(v.id),
        "aria-current": String(current?.id === v.id), onclick: () => select(v.id),
      },
      h("div", { class: "top" }, h("strong", {}, `${title(v.kind)} #${v.id}`), h("span", { class: "spacer" }), stateBadge(v.status)),
      h("div", { class: "small muted" }, fmtTime(v.created_at), f1 !== null ? ` · F1 ${fmtNum(f1 * 100, 1)}` : "")));
    }
    const target = selectId ?? current?.id ?? (versions.find((v) => v.status === "active") || versions[0]).id;
    await select(target);
  }

  let selectToken = 0;
  async function select(id) {
    const token = ++selectToken;
    const v = await api.get(`/projects/${project.id}/models/${id}`);
    if (token !== selectToken) return; // a later click won
    current = v;
    for (const b of listEl.querySelectorAll(".version")) b.setAttribute("aria-current", String(Number(b.dataset.version) === id));
    drawDetail(v);
  }

  function drawDetail(v) {
    clear(detailEl);
    const promote = h("button", { class: "btn primary", type: "button", id: "promote", disabled: v.status === "active" || !isAdmin,
      title: isAdmin ? "" : "Only project admins promote models", onclick: () => doPromote(v) }, v.status === "active" ? "Active" : "Promote to active");
    // Offered only where the server would do it: an earlier promoted version of this kind.
    const canRollBack = v.status === "active" && versions.some((o) => o.kind === v.kind && o.id !== v.id && o.status === "retired" && o.promoted_at);
    const rollback = canRollBack
      ? h("button", { class: "btn", type: "button", id: "rollback", disabled: !isAdmin, onclick: () => doRollback(v) }, "Roll back")
      : null;
    const evaluate = h("button", { class: "btn", type: "button", id: "evaluate", onclick: () => doEvaluate(v) }, "Evaluate…");
    const predict = h("button", { class: "btn", type: "button", id: "predict-with", onclick: () => doPredict(v) }, "Predict with this…");
    // An ensemble has no file of its own: its members each download theirs.
    const onnx = !isEnsemble(v) && v.file_size
      ? h("button", { class: "btn", type: "button", id: "download-onnx",
        title: "The model as an ONNX file, to run with onnxruntime without this service",
        onclick: (event) => doDownloadOnnx(v, event.currentTarget) }, "Download ONNX")
      : null;
    const metrics = v.metrics || {};
    const held = metrics.held_out?.per_class ? metrics.held_out : null;
    const report = held || (metrics.per_class ? metrics : null);
    detailEl.append(
      h("section", { class: "card", "aria-labelledby": "d-title" },
        h("div", { class: "row" },
          h("h2", { id: "d-title", style: { margin: 0 } }, `${title(v.kind)} #${v.id}`), stateBadge(v.status),
          h("span", { class: "spacer" }), evaluate, predict, onnx, rollback, promote),
        versionSummary(v, classes, isEnsemble(v)),
      ),
      // Element.append writes a null as the text "null": a version with no held-out
      // scores has no card.
      heldOutCard(v, classes, versions, kinds) || "",
      metricsCard(metrics, report, held, classes),
    );
  }

  // Promote and evaluate live in models-actions.js; they see the screen through `page`.
  const page = { project, root, title, versions: () => versions, load: (id) => load(id) };
  const doPromote = (v) => promoteVersion(page, v);
  const doEvaluate = (v) => evaluateVersion(page, v);
  const doRollback = (v) => rollBackVersion(page, v);
  const doDownloadOnnx = (v, button) => downloadOnnx(page, v, button);

  async function doPredict(v) {
    const ok = await confirmRun(`Predict with #${v.id}`, [
      ["Model", `${title(v.kind)} #${v.id} (${v.status})`],
      ["Data", "every image of the project without a prediction from this version"],
      ["Grid", `${project.rows} × ${project.cols}`],
    ], null, "Start prediction");
    if (!ok) return;
    try {
      const job = await api.post(`/projects/${project.id}/jobs`, { kind: "predict", params: { model_version_id: v.id } });
      toast(`Prediction queued as job #${job.id}`, "ok", { carry: true });
      navigate(`/p/${project.id}/jobs`);
    } catch (err) {
      // The same prediction already queued or running: follow that one.
      const existing = err instanceof ApiError ? err.problem?.existing_job : null;
      toast(existing ? `Already queued as job #${existing.id}` : err.message, existing ? "ok" : "bad", { carry: Boolean(existing) });
      if (existing) navigate(`/p/${project.id}/jobs`);
    }
  }

  async function makeEnsemble() {
    const parts = ensembleParts(kinds, versions);
    const refusal = ensembleRefusal(parts);
    if (refusal) {
      toast(refusal, "bad");
      return;
    }
    const { picked } = parts;
    const ok = await confirmRun("Combine into an ensemble", [
      ["Members", picked.map((v) => `${title(v.kind)} #${v.id}`).join(" + ")],
      ["Method", "standardised logits averaged, then softmax"],
      ["Status", "a new candidate; promote it to use it"],
    ], null, "Create ensemble");
    if (!ok) return;
    try {
      const v = await api.post(`/projects/${project.id}/models/ensemble`, { component_ids: picked.map((v) => v.id) });
      toast(`Ensemble #${v.id} created`, "ok");
      await load(v.id);
    } catch (err) {
      toast(err.message, "bad");
    }
  }

  await load();
}

/**
 * What an ensemble would combine: the registry's member kinds in its order, and for
 * each its active version, else its newest (undefined where the kind has none).
 */
function ensembleParts(kinds, versions) {
  const members = Object.values(kinds).filter((k) => k.ensemble_member);
  const pick = (kind) => versions.find((v) => v.kind === kind && v.status === "active") || versions.find((v) => v.kind === kind);
  return { members, picked: members.map((k) => pick(k.name)) };
}

/** Why no ensemble can be made of these parts, in words; null when it can. */
function ensembleRefusal({ members, picked }) {
  if (!members.length) return "The server did not say which models an ensemble combines: reload the page and try again.";
  if (!picked.some((v) => !v)) return null;
  const names = members.map((k) => k.title).join(" and a ");
  return `An ensemble needs a ${names} version: train ${members.length > 2 ? "each" : "both"} first.`;
}

/** The version's facts: when and from what it was made, what it runs, how sure it is. */
function versionSummary(v, classes, ensemble) {
  const ts = v.training_set || {};
  const perClass = new Array(classes.length).fill(0);
  for (const row of ts.images || []) perClass[row[2]] = (perClass[row[2]] || 0) + 1;
  const metrics = v.metrics || {};
  return h("dl", { class: "summary" },
    h("dt", {}, "Created"), h("dd", {}, `${fmtTime(v.created_at)}${v.job_id ? ` by job #${v.job_id}` : ""}`),
    v.promoted_at ? [h("dt", {}, "Promoted"), h("dd", {}, fmtTime(v.promoted_at))] : null,
    v.note ? [h("dt", {}, "Note"), h("dd", { id: "version-note" }, v.note)] : null,
    v.parent_id ? [h("dt", {}, "Fine-tuned from"), h("dd", {}, `#${v.parent_id}`)] : null,
    v.components?.length ? [h("dt", {}, "Members"), h("dd", {}, v.components.map((c) => `#${c}`).join(" + "))] : null,
    h("dt", {}, "Trained on"), h("dd", { id: "training-summary" },
      ts.num_images !== undefined
        ? `${ts.num_images} tagged images${ts.num_reviewed_cells ? `, ${ts.num_reviewed_cells} reviewed cells` : ""}` +
          (ts.set_aside_for_scoring ? ` (not the ${ts.set_aside_for_scoring} photos set aside for scoring)` : "")
        : ensemble ? "its members' data" : "–"),
    ts.images?.length ? [h("dt", {}, "Tags"), h("dd", {}, classes.map((c, i) => `${c.name} ${perClass[i]}`).join(" · "))] : null,
    ts.hash ? [h("dt", {}, "Snapshot"), h("dd", { class: "mono" }, ts.hash.slice(0, 16))] : null,
    Object.keys(v.hyperparameters || {}).length ? [h("dt", {}, "Settings"),
      h("dd", { class: "mono" }, Object.entries(v.hyperparameters).filter(([, x]) => typeof x !== "object").map(([k, x]) => `${k}=${x}`).join("  "))] : null,
    [h("dt", {}, "Confidence"), h("dd", { id: "confidence-summary" }, confidenceText(metrics.calibration))],
    v.file_size ? [h("dt", {}, "Bundle"), h("dd", {}, `${(v.file_size / 1e6).toFixed(1)} MB · sha256 ${v.file_sha256?.slice(0, 12)}`)] : null,
  );
}

function headline(metrics) {
  if (!metrics) return null;
  // One key schema (ml.metrics): `f1` in the evaluate job's and the held-out scores,
  // `val_f1` from the trainer's own validation split.
  for (const x of [metrics.held_out?.f1, metrics.held_out_eval?.candidate?.f1, metrics.val_f1]) {
    if (typeof x === "number") return x;
  }
  return null;
}

function metricsCard(metrics, report, held, classes) {
  const card = h("section", { class: "card", "aria-labelledby": "m-title" }, h("h2", { id: "m-title" }, "Metrics"));
  const scalars = Object.entries(metrics).filter(([, x]) => typeof x === "number");
  if (held) {
    card.append(h("p", { class: "small muted" },
      `Scored on ${held.cells ?? held.held_out_cells} reviewed cells of ${held.held_out_images ?? "?"} held-out images${held.evaluated_at ? `, ${fmtTime(held.evaluated_at)}` : ""}.`));
  } else if (metrics.held_out?.note) {
    card.append(h("p", { class: "notice small" }, metrics.held_out.note));
  }
  if (!report && !scalars.length) {
    card.append(h("p", { class: "muted" }, "No metrics yet: review some cells on images outside the training set, then press Evaluate."));
    return card;
  }
  if (scalars.length) {
    card.append(h("div", { class: "row", style: { gap: "18px", marginBottom: "12px" } },
      scalars.map(([k, x]) => h("div", {}, h("div", { class: "small muted" }, k.replace(/_/g, " ")),
        h("div", { class: "num", style: { fontSize: "18px", fontWeight: 650 } }, Math.abs(x) <= 1 ? fmtNum(x, 3) : fmtNum(x, 1))))));
  }
  if (report) {
    const names = Object.keys(report.per_class);
    const overall = [["Weighted F1", report.f1], ["Presence F1 (seagrass vs background)", report.binary_f1], ["Accuracy", report.accuracy]];
    card.append(
      h("div", { class: "row", style: { gap: "24px", marginBottom: "12px" } }, overall.filter(([, x]) => typeof x === "number").map(([k, x]) =>
        h("div", {}, h("div", { class: "small muted" }, k), h("div", { class: "num", style: { fontSize: "22px", fontWeight: 700, color: "var(--accent-strong)" } }, `${(x * 100).toFixed(1)}`)))),
      h("table", { class: "data", id: "metrics-table" },
        h("thead", {}, h("tr", {}, h("th", {}, "Class"), h("th", { class: "num" }, "Precision"), h("th", { class: "num" }, "Recall"), h("th", { class: "num" }, "F1"), h("th", { class: "num" }, "Cells"))),
        h("tbody", {}, names.map((n) => {
          const s = report.per_class[n];
          const c = classes.find((x) => x.name === n);
          return h("tr", {},
            h("td", {}, h("span", { class: "chip" }, h("span", { class: "dot", style: { background: c?.colour || "#999" } }), n)),
            // No reviewed cell of a class: its recall and F1 are undefined, not zero.
            h("td", { class: "num" }, fmtNum(s.precision * 100, 1)),
            h("td", { class: "num" }, s.support ? fmtNum(s.recall * 100, 1) : "–"),
            h("td", { class: "num" }, h("strong", {}, s.support ? fmtNum(s.f1 * 100, 1) : "–")), h("td", { class: "num" }, String(s.support)));
        }))),
    );
    const matrix = report.confusion_matrix;
    if (Array.isArray(matrix) && matrix.length) {
      card.append(h("h3", { style: { marginTop: "18px" } }, "Confusion matrix"), heatmap(matrix, names.length ? names : classes.map((c) => c.name)));
    }
  }
  return card;
}

/** Confusion matrix as an SVG heat map, rows = reviewed truth, columns = prediction,
 *  shaded by row-normalised share with the count printed in each cell. */
export function heatmap(matrix, names, { id = "confusion", rowsLabel = "Reviewed", colsLabel = "Predicted", what = "Confusion matrix" } = {}) {
  const n = matrix.length;
  const cell = Math.max(42, Math.min(76, 380 / n));
  const left = 110;
  const top = 70;
  const width = left + n * cell + 10;
  const height = top + n * cell + 30;
  const el = svg("svg", { class: "heatmap", width, height, viewBox: `0 0 ${width} ${height}`, role: "img", id,
    "aria-label": `${what} for ${n} classes; rows are ${rowsLabel.toLowerCase()}, columns ${colsLabel.toLowerCase()}` });
  el.append(svg("text", { x: left + (n * cell) / 2, y: 14, "text-anchor": "middle", "font-size": 12, "font-weight": 650, fill: "#4c5a61" }, colsLabel));
  el.append(svg("text", { x: 14, y: top + (n * cell) / 2, "text-anchor": "middle", "font-size": 12, "font-weight": 650, fill: "#4c5a61",
    transform: `rotate(-90 14 ${top + (n * cell) / 2})` }, rowsLabel));
  names.forEach((name, j) => {
    el.append(svg("text", { x: left + j * cell + cell / 2, y: top - 10, "text-anchor": "middle", "font-size": 11.5, fill: "#1d2a30" }, short(name)));
    el.append(svg("text", { x: left - 8, y: top + j * cell + cell / 2 + 4, "text-anchor": "end", "font-size": 11.5, fill: "#1d2a30" }, short(name)));
  });
  matrix.forEach((row, i) => {
    const total = row.reduce((a, b) => a + b, 0) || 1;
    row.forEach((count, j) => {
      const share = count / total;
      const x = left + j * cell;
      const y = top + i * cell;
      el.append(svg("rect", { x, y, width: cell - 2, height: cell - 2, rx: 3, fill: heat(share), stroke: i === j ? "#0a4f57" : "none", "stroke-width": i === j ? 1.5 : 0 },
        svg("title", {}, `${rowsLabel} ${names[i]}, ${colsLabel.toLowerCase()} ${names[j]}: ${plural(count, "cell")} (${(share * 100).toFixed(1)}% of the row)`)));
      el.append(svg("text", { x: x + cell / 2 - 1, y: y + cell / 2 + 1, "text-anchor": "middle", "font-size": 12, "font-weight": 650,
        fill: share > 0.55 ? "#fff" : "#1d2a30", "pointer-events": "none" }, String(count)));
      el.append(svg("text", { x: x + cell / 2 - 1, y: y + cell / 2 + 14, "text-anchor": "middle", "font-size": 9.5,
        fill: share > 0.55 ? "#e0efef" : "#6e7a80", "pointer-events": "none" }, `${Math.round(share * 100)}%`));
    });
  });
  return el;
}

function short(name) {
  return name.length > 12 ? `${name.slice(0, 11)}…` : name;
}
