// The human-in-the-loop panels of the Models screen: the retraining policy (when and why
// the next training starts, editable by project admins), a new version's held-out scores
// next to the active one's, and CLIP pseudo-labels against human-reviewed cells.

import { api } from "./api.js";
import { h, clear, toast, dialog, fmtTime, fmtNum } from "./ui.js";
import { modelKinds, kindTitle } from "./data.js";
import { plural } from "./words.js";
import { TRAIN_FIELDS, trainParams } from "./policy-params.js";

/** The retraining policy card; `onSaved` runs after a successful save. */
export async function policyPanel(project, { onSaved = () => {} } = {}) {
  const isAdmin = project.role === "admin";
  const card = h("section", { class: "card", id: "retraining-policy", "aria-labelledby": "pol-title" },
    h("h2", { id: "pol-title" }, "Retraining policy"), h("p", { class: "muted small" }, "Loading…"));
  let policy;
  let registry;
  let retrained;
  try {
    [policy, registry] = await Promise.all([api.get(`/projects/${project.id}/retraining-policy`), modelKinds()]);
    // Automatic retraining trains the ensemble's members (as the server's policy checks).
    retrained = Object.fromEntries(Object.values(registry).filter((k) => k.ensemble_member).map((k) => [k.name, k.title]));
  } catch (err) {
    clear(card).append(h("h2", { id: "pol-title" }, "Retraining policy"), h("div", { class: "error-box" }, err.message));
    return card;
  }
  draw(policy);
  return card;

  function draw(p) {
    const d = p.defaults || {};
    const dflt = (key, fmt = (x) => String(x)) => (d[key] === undefined ? "" : ` · default ${fmt(d[key])}`);
    const field = (id, label, hint, input) => h("div", { class: "field" },
      h("label", { for: id }, label, h("span", { class: "hint" }, hint)), input);
    const num = (id, value, attrs = {}) => h("input", { id, type: "number", value: String(value), disabled: !isAdmin, ...attrs });
    const check = (id, label, checked, hint = "") => h("label", { class: "check", for: id },
      h("input", { id, type: "checkbox", checked: Boolean(checked), disabled: !isAdmin }), label,
      hint ? h("span", { class: "hint small muted" }, hint) : null);

    const mode = h("select", { id: "pol-mode", disabled: !isAdmin },
      h("option", { value: "manual", selected: p.mode === "manual" }, "By hand (train from the buttons above)"),
      h("option", { value: "auto", selected: p.mode === "auto" }, "Automatically, after a batch of reviews"));
    const kinds = h("div", { class: "row", role: "group", "aria-label": "Models retrained automatically" },
      Object.entries(retrained).map(([k, name]) => check(`pol-kind-${k}`, name, p.kinds.includes(k))));

    const next = p.next_training || {};
    const nextEl = h("div", { id: "next-training", class: next.due && next.mode === "auto" && !next.frozen ? "next-training notice" : "next-training" },
      h("strong", {}, "Next training: "), plain(next),
      h("ul", { class: "small" }, (next.kinds || []).map((k) => h("li", { "data-kind": k.kind, title: k.reason || "" },
        h("strong", {}, `${kindTitle(registry, k.kind)}: `), kindText(k, p)))));
    const held = p.held_out || {};
    const heldEl = h("p", { class: "small muted", id: "held-out-summary" },
      `Held out for scoring: ${held.held_out_images ?? 0} of ${held.reviewed_images ?? 0} reviewed images `,
      `(${fmtNum((held.share ?? p.held_out_share) * 100, 0)} %; never trained on, chosen by a stable hash so the set only grows as review grows).`);

    // The settings automatic retraining trains with; an empty field keeps the default
    // (a retraining that continues from the serving model has its own, shorter one).
    const tp = p.train_params || {};
    const trainSettings = h("fieldset", { class: "train-settings", id: "pol-train-params" },
      h("legend", {}, "Settings automatic trainings use"),
      h("div", { class: "policy-grid" }, Object.entries(retrained).flatMap(([k, name]) => TRAIN_FIELDS.map(([key, label, min, max]) => {
        const fallback = d.train_params?.[k]?.[key];
        const finetune = d.finetune_params?.[k]?.[key];
        const hint = finetune === undefined ? ` · default ${fallback}` : ` · default ${finetune} when it continues from the serving model, else ${fallback}`;
        return field(`pol-${k}-${key}`, `${name}: ${label}`, tp[k]?.[key] === undefined ? hint : "",
          num(`pol-${k}-${key}`, tp[k]?.[key] ?? "", { min: String(min), max: String(max), step: "1", placeholder: `default ${finetune ?? fallback}` }));
      }))));
    const save = h("button", { class: "btn primary", type: "submit", id: "pol-save", disabled: !isAdmin }, "Save policy");
    const form = h("form", { id: "policy-form", "aria-label": "Retraining policy" },
      h("div", { class: "policy-grid" },
        field("pol-mode", "When to train", dflt("mode", (m) => (m === "manual" ? "by hand" : m)), mode),
        field("pol-images", "Newly reviewed images that start a training", dflt("min_new_reviewed_images"), num("pol-images", p.min_new_reviewed_images, { min: "1", step: "1" })),
        field("pol-cells", "…or new reviewed cells", dflt("min_new_cells"), num("pol-cells", p.min_new_cells, { min: "1", step: "1" })),
        field("pol-labels", "…or new image labels", dflt("min_new_image_labels"), num("pol-labels", p.min_new_image_labels, { min: "1", step: "1" })),
        field("pol-share", "Held-out share of reviewed images (%)", dflt("held_out_share", (x) => `${fmtNum(x * 100, 0)} %`),
          num("pol-share", fmtNum(p.held_out_share * 100, 0), { min: "0", max: "90", step: "1" })),
        field("pol-margin", "Promote when better by (F1 points)", dflt("promote_margin_f1_points"),
          num("pol-margin", p.promote_margin_f1_points, { min: "-100", max: "100", step: "0.5" })),
        h("div", { class: "field" }, h("span", { class: "small", style: { fontWeight: 600 } }, "Retrain"), kinds),
      ),
      trainSettings,
      check("pol-frozen", "Freeze: start no training and promote nothing automatically", p.frozen),
      check("pol-promote", "Promote a better new version automatically", p.auto_promote, "(otherwise it stays a candidate)"),
      h("div", { class: "row" }, save,
        h("span", { class: "small muted", id: "pol-updated" }, p.updated_at ? `Last changed ${fmtTime(p.updated_at)}` : "Never changed: these are the defaults."),
        isAdmin ? null : h("span", { class: "small muted" }, "Only project admins change the policy.")),
    );
    form.addEventListener("submit", async (e) => {
      e.preventDefault();
      if (!isAdmin) return;
      const body = {
        mode: mode.value,
        frozen: form.querySelector("#pol-frozen").checked,
        auto_promote: form.querySelector("#pol-promote").checked,
        min_new_reviewed_images: Number(form.querySelector("#pol-images").value),
        min_new_cells: Number(form.querySelector("#pol-cells").value),
        min_new_image_labels: Number(form.querySelector("#pol-labels").value),
        held_out_share: Number(form.querySelector("#pol-share").value) / 100,
        promote_margin_f1_points: Number(form.querySelector("#pol-margin").value),
        kinds: Object.keys(retrained).filter((k) => form.querySelector(`#pol-kind-${k}`).checked),
        train_params: Object.fromEntries(Object.keys(retrained).map((k) => [k, trainParams(tp[k], (key) => form.querySelector(`#pol-${k}-${key}`).value)])),
      };
      const bad = [["min_new_reviewed_images", "Newly reviewed images"], ["min_new_cells", "New reviewed cells"], ["min_new_image_labels", "New image labels"]]
        .find(([k]) => !Number.isInteger(body[k]) || body[k] < 1);
      if (bad) return toast(`${bad[1]}: a whole number of at least 1`, "bad");
      if (!(body.held_out_share >= 0 && body.held_out_share <= 0.9)) return toast("Held-out share: 0 to 90 %", "bad");
      if (!Number.isFinite(body.promote_margin_f1_points)) return toast("Promotion margin: a number of F1 points", "bad");
      if (!body.kinds.length) return toast("Choose at least one model to retrain", "bad");
      if (body.mode === "auto" && p.mode !== "auto" && !body.frozen) {
        const ok = await dialog({ title: "Train automatically?",
          body: h("p", {}, "Trainings that are already due start as soon as you save; later ones start when enough new labels arrive."),
          buttons: [{ label: "Cancel", value: false }, { label: "Save and train automatically", value: true, primary: true }] });
        if (!ok) return;
      }
      save.disabled = true;
      try {
        const saved = await api.put(`/projects/${project.id}/retraining-policy`, body);
        toast("Retraining policy saved", "ok");
        clear(card);
        draw(saved);
        onSaved(saved);
      } catch (err) {
        save.disabled = false;
        toast(`Not saved: ${err.message}`, "bad");
      }
    });
    clear(card).append(h("h2", { id: "pol-title" }, "Retraining policy"), nextEl, heldEl, form);
  }
}

function plain(next) {
  if (next.frozen) return "none: the policy is frozen, so nothing trains or is promoted automatically.";
  if (next.mode !== "auto") return "when you start it (trainings are by hand; switch to automatic below).";
  if (next.running_job_id) return `after training job #${next.running_job_id}, which runs now; reviews saved meanwhile count for the next one.`;
  if (next.due) return "now: enough new reviews have arrived.";
  return "after a batch of new reviews, as each model's line says.";
}

/** A kind's line: what arrived since its last training, and what starts the next. */
export function kindText(k, p) {
  if (k.active_job_id) return `training now (job #${k.active_job_id}); reviews saved meanwhile count for the next one.`;
  if (!k.last_training_at) return "never trained: Train makes the first model; retraining follows your reviews after that.";
  const since = `last trained ${fmtTime(k.last_training_at)}; since then ${plural(k.new_reviewed_images ?? 0, "newly reviewed image")}, ` +
    `${plural(k.new_reviewed_cells, "reviewed cell")} and ${plural(k.new_image_labels, "image label")}`;
  if (p.mode !== "auto") return `${since}. By hand: nothing starts until you press Retrain now (Review) or Train.`;
  if (p.frozen) return `${since}. Frozen: nothing starts by itself.`;
  if (k.due) return `${since}: due now.`;
  if (k.reason?.includes("is queued") || k.reason?.includes("is running")) return `${since}; waits for the training that runs.`;
  return `${since}. The next starts after ${plural(k.reviewed_images_needed ?? 0, "more reviewed image")}, ` +
    `${plural(k.cells_needed, "more reviewed cell")} or ${plural(k.image_labels_needed, "more image label")}, whichever comes first.`;
}

const ROWS = [
  ["f1", "Weighted F1"],
  ["macro_f1", "Macro F1"],
  ["binary_f1", "Presence F1"],
  ["accuracy", "Accuracy"],
];

/** A version's held-out evaluation next to the active version's, when its metrics have one. */
export function heldOutCard(version, classes, versions = [], kinds = {}) {
  const ev = version.metrics?.held_out_eval;
  if (!ev) return null;
  const card = h("section", { class: "card", id: "held-out-eval", "aria-labelledby": "ho-title" },
    h("h2", { id: "ho-title" }, "Held-out scores"));
  // An active version scored when a newer candidate arrived stores only its own side.
  const mine = ev.candidate || ev.scores;
  const other = ev.candidate ? ev.active : null;
  const decision = ev.decision ? h("span", { class: `badge ${ev.decision === "promoted" ? "ok" : ev.decision === "kept" ? "info" : "neutral"}` },
    ev.decision === "kept" ? "kept as candidate" : ev.decision) : null;
  card.append(h("p", { class: "small" }, decision, " ",
    ev.reason || ev.note || (ev.against_candidate ? `Scored against candidate #${ev.against_candidate}` : ""),
    ev.evaluated_at ? h("span", { class: "muted" }, ` · ${fmtTime(ev.evaluated_at)}`) : null));
  if (!mine) return card;
  const cols = [[`This version #${version.id}`, mine]];
  if (other) {
    // The project's active model, which may be of the other kind (the newest promoted).
    const kind = versions.find((x) => x.id === other.model_version_id)?.kind;
    const name = kind ? kindTitle(kinds, kind) : "";
    cols.push([`Active ${name ? `${name} ` : ""}#${other.model_version_id ?? "?"}`, other]);
  }
  const pct = (x) => (typeof x === "number" ? fmtNum(x * 100, 1) : "–");
  const better = (key, a, b) => (other && typeof a?.[key] === "number" && typeof b?.[key] === "number" && a[key] > b[key]);
  const rows = ROWS.map(([key, label]) => h("tr", {}, h("td", {}, label),
    cols.map(([, s], j) => h("td", { class: `num${j === 0 && better(key, mine, other) ? " better" : ""}` }, pct(s[key])))));
  for (const c of classes) {
    rows.push(h("tr", {}, h("td", {}, `F1 ${c.name}`),
      cols.map(([, s]) => h("td", { class: "num" }, s.per_class?.[c.name]?.support ? pct(s.per_class[c.name].f1) : "–"))));
  }
  for (const c of classes) {
    rows.push(h("tr", {}, h("td", {}, `Cover error ${c.name} (pts)`),
      cols.map(([, s]) => h("td", { class: "num" }, typeof s.cover_error?.[c.name] === "number" ? fmtNum(s.cover_error[c.name], 1) : "–"))));
  }
  card.append(
    h("p", { class: "small muted" }, `${mine.cells ?? ev.held_out_cells ?? "?"} reviewed cells of ${ev.held_out_images ?? "?"} held-out images`,
      typeof ev.margin_f1_points === "number" ? `; promotion needs +${fmtNum(ev.margin_f1_points, 1)} F1 points.` : "."),
    h("table", { class: "data compare", id: "held-out-table" },
      h("thead", {}, h("tr", {}, h("th", {}, "Score (×100)"), cols.map(([name]) => h("th", { class: "num" }, name)))),
      h("tbody", {}, rows)));
  return card;
}

/** CLIP pseudo-labels (columns) against human-reviewed cells (rows) as a heat map. */
export async function clipConfusionCard(project, heatmap) {
  const card = h("section", { class: "card", id: "clip-confusion-card", "aria-labelledby": "cc-title" },
    h("h2", { id: "cc-title" }, "CLIP pseudo-labels vs reviewed cells"));
  let data;
  let caps;
  try {
    [data, caps] = await Promise.all([api.get(`/projects/${project.id}/pseudo-label-confusion`), api.get("/capabilities").catch(() => null)]);
  } catch (err) {
    card.append(h("p", { class: "muted" }, err.status === 409 ? err.message : `Not available: ${err.message}`));
    return card;
  }
  // Without CLIP there are no new pseudo-labels to make: the Train card says who can add it.
  if (!data.cells_compared && caps?.clip && !caps.clip.available) {
    card.append(h("p", { class: "muted", id: "clip-note" }, "No CLIP pseudo-labels: this server has no CLIP weights (the Train and predict card above says who can add them)."));
    return card;
  }
  const hint = h("p", { class: "small", id: "clip-hint" },
    "Where rows and columns disagree, CLIP's prompts describe the class poorly: ",
    h("a", { href: `#/p/${project.id}/settings`, id: "edit-prompts" }, "edit the CLIP prompts"),
    " and run the pseudo-labels again.");
  if (!data.cells_compared) {
    card.append(h("p", { class: "muted", id: "clip-note" }, data.note || "No reviewed cell has a CLIP pseudo-label yet."), hint);
    return card;
  }
  const src = data.source
    ? data.source.kind === "pseudo_label_job" ? `pseudo-label job #${data.source.id}` : `SeaCLIP #${data.source.id}'s own pseudo-labels`
    : data.pseudo_label_job_id ? `pseudo-label job #${data.pseudo_label_job_id}` : "the latest pseudo-labels";
  card.append(
    h("p", { class: "small muted" }, `${data.cells_compared} reviewed cells compared with ${src}. Agreement `,
      h("strong", { id: "clip-agreement" }, typeof data.agreement === "number" ? `${fmtNum(data.agreement * 100, 1)} %` : "–"), "."),
    hint,
    heatmap(data.matrix, data.classes, { id: "clip-confusion", rowsLabel: "Reviewed", colsLabel: "CLIP pseudo-label",
      what: "CLIP pseudo-labels against reviewed cells" }),
  );
  const per = data.per_class || {};
  const names = data.classes.filter((n) => per[n]);
  if (names.length) {
    card.append(h("table", { class: "data", id: "clip-per-class", style: { marginTop: "10px" } },
      h("thead", {}, h("tr", {}, h("th", {}, "Class"), h("th", { class: "num" }, "Precision"), h("th", { class: "num" }, "Recall"), h("th", { class: "num" }, "F1"), h("th", { class: "num" }, "Cells"))),
      h("tbody", {}, names.map((n) => {
        const s = per[n];
        return h("tr", {}, h("td", {}, n), h("td", { class: "num" }, fmtNum((s.precision ?? 0) * 100, 1)),
          h("td", { class: "num" }, s.support ? fmtNum(s.recall * 100, 1) : "–"),
          h("td", { class: "num" }, s.support ? fmtNum(s.f1 * 100, 1) : "–"), h("td", { class: "num" }, String(s.support ?? 0)));
      }))));
  }
  return card;
}
