// The Train panel: the primary Train button (train.js) and, for experts, one card per
// step. Each first shows what will run on which data (a summary dialog), and only then
// submits the job.

import { api, ApiError } from "./api.js";
import { h, toast, dialog } from "./ui.js";
import { imageStats } from "./stats.js";
import { navigate } from "./state.js";
import { servingOf } from "./data.js";
import { jobKinds } from "./jobkinds.js";
import { trainControl } from "./train.js";
import { plural } from "./words.js";
import { planNotice } from "./plan-view.js";

/** The registry's kinds that have a step card, as the cards and their forms need them:
 * each form field with its type, default and bounds from the kind's parameter schema. */
async function stepActions() {
  const kinds = await jobKinds();
  return kinds.list.filter((k) => k.card).map((k) => {
    const props = k.params_schema.properties || {};
    return {
      kind: k.name,
      title: k.title,
      text: k.card.text,
      data: k.card.data,
      needsClip: k.needs_clip,
      // A kind that takes a model version predicts with what serves unless told.
      usesServing: "model_version_id" in props,
      fields: k.card.fields.map((f) => ({ ...f, schema: props[f.name] || {} })),
    };
  });
}

export async function actionsPanel(project) {
  const plan = await api.get(`/projects/${project.id}/train`).catch(() => null);
  const clipStep = plan?.plan.steps.find((s) => s.step === "seaclip");
  const clipMissing = clipStep && !clipStep.run ? clipStep : null;
  const grid = h("div", { class: "action-grid" });
  const actions = await stepActions().catch((err) => {
    grid.append(h("p", { class: "notice small", role: "alert" }, `The single steps could not be loaded (${err.message}); reload the page to try again.`));
    return [];
  });
  for (const action of actions) {
    const blocked = action.needsClip && clipMissing;
    const btn = h("button", { class: "btn small", type: "button", "data-action": action.kind,
      "aria-label": `Start ${action.title}`, disabled: Boolean(blocked), title: blocked ? "This server has no CLIP weights" : "",
      onclick: () => startJob(project, action) }, "Start…");
    grid.append(h("div", { class: "action-card" },
      h("strong", {}, action.title), h("p", {}, action.text),
      // The plan's notice above says why and who can fix it; once is enough.
      blocked ? h("p", { class: "small muted" }, "Needs CLIP weights, which this server lacks (see the note above).") : null,
      h("div", {}, btn)));
  }
  return h("section", { class: "card", "aria-labelledby": "actions-title" },
    h("h2", { id: "actions-title" }, "Train and predict"),
    h("div", { class: "train-main" },
      h("p", {}, "Train runs the whole recipe: every step below, in order, then predicts every image with the result."),
      plan ? h("p", { id: "train-plan" }, plan.plan.summary) : null,
      plan ? planNotice(plan.plan) : null,
      plan ? h("p", { class: "small muted", id: "serving-label" }, `Serving now: ${plan.serving.label}`) : null,
      ...trainControl(project, plan)),
    h("details", { class: "expert" }, h("summary", {}, "Steps one at a time (for experts)"), grid));
}

async function startJob(project, action) {
  let stats;
  try {
    stats = await imageStats(project);
  } catch (err) {
    toast(err.message, "bad");
    return;
  }
  const inputs = {};
  const fields = [];
  for (const { name, label, choices, schema } of action.fields) {
    const id = `job-${name}`;
    if (choices.length) {
      inputs[name] = h("select", { id }, choices.map(([v, t]) => h("option", { value: v, selected: v === schema.default }, t)));
      fields.push(h("div", { class: "field" }, h("label", { for: id }, label), inputs[name]));
    } else if (schema.type === "boolean") {
      inputs[name] = h("input", { type: "checkbox", id, checked: schema.default ?? false });
      fields.push(h("label", { class: "inline-field", for: id }, inputs[name], label));
    } else {
      inputs[name] = h("input", { type: "number", id, value: String(schema.default ?? ""), min: String(schema.minimum ?? ""), max: String(schema.maximum ?? ""), style: { width: "110px" } });
      fields.push(h("div", { class: "field" }, h("label", { for: id }, label), inputs[name]));
    }
  }
  const dataText = action.data === "tagged"
    ? `${plural(stats.tagged, "tagged image")} of ${stats.total}`
    : `all ${plural(stats.total, "image")}`;
  const perClass = project.classList.map((c, i) => `${c.name} ${stats.perClass[i] ?? 0}`).join(" · ");
  const serving = action.usesServing ? await servingOf(project.id).catch(() => null) : null;
  const dl = h("dl", { class: "summary" },
    h("dt", {}, "Job"), h("dd", {}, action.title),
    h("dt", {}, "Project"), h("dd", {}, project.name),
    h("dt", {}, "Data"), h("dd", { id: "job-data" }, dataText),
    action.data === "tagged" ? [h("dt", {}, "Tags"), h("dd", {}, perClass)] : null,
    h("dt", {}, "Grid"), h("dd", {}, `${project.rows} × ${project.cols} patches per image`),
    h("dt", {}, "Classes"), h("dd", {}, project.classList.map((c) => c.name).join(", ")),
    action.usesServing ? [h("dt", {}, "Model"), h("dd", {}, serving?.version_id != null ? `${serving.label} (serving)` : "what serves the project (nothing yet: press Train)")] : null,
  );
  const warn = action.data === "tagged" && stats.tagged === 0
    ? h("p", { class: "notice small" }, "No image is tagged yet: tag images in the gallery first (keys 1…N).")
    : null;
  const ok = await dialog({
    title: `${action.title}: check before starting`,
    body: h("div", {}, dl, warn, fields.length ? h("hr") : null, fields),
    buttons: [{ label: "Cancel", value: false }, { label: "Start job", value: true, primary: true }],
  });
  if (!ok) return;
  const params = {};
  for (const [key, input] of Object.entries(inputs)) {
    if (input.type === "checkbox") params[key] = input.checked;
    else if (input.type === "number") params[key] = Number(input.value);
    else params[key] = input.value;
  }
  try {
    const job = await api.post(`/projects/${project.id}/jobs`, { kind: action.kind, params });
    toast(`Job #${job.id} queued: ${action.title}`, "ok", { carry: !location.hash.endsWith("/jobs") });
    // The jobs screen shows it at once, before the event stream reports it.
    window.dispatchEvent(new CustomEvent("seagrass:job", { detail: job }));
    if (!location.hash.endsWith("/jobs")) navigate(`/p/${project.id}/jobs`);
  } catch (err) {
    const existing = err instanceof ApiError ? err.problem?.existing_job : null;
    toast(existing ? `${err.message} (job #${existing.id})` : err.message, "bad");
  }
}
