// Buttons that start pseudo-labelling, training and prediction. Each first shows what
// will run on which data (a summary dialog), and only then submits the job.

import { api, ApiError } from "./api.js";
import { h, toast, dialog } from "./ui.js";
import { imageStats } from "./stats.js";
import { navigate } from "./state.js";
import { modelVersions, latestActive } from "./data.js";

const ACTIONS = [
  {
    kind: "pseudo_label",
    title: "CLIP pseudo-labels",
    text: "Zero-shot CLIP marks each patch of the tagged images as background or seagrass: SeaCLIP's training labels.",
    params: [["patch_size", "Patch size (px)", 224, 16, 1024]],
    data: "tagged",
  },
  {
    kind: "pretrain_simclr",
    title: "Pretrain encoder (SimCLR)",
    text: "Self-supervised contrastive pretraining on every image's patches; no labels needed.",
    params: [["epochs", "Epochs", 10, 1, 1000], ["patch_size", "Patch size (px)", 64, 16, 1024]],
    data: "all",
  },
  {
    kind: "train_seafeats",
    title: "Train SeaFeats",
    text: "Learns patch maps from the image tags with the feature-similarity loss.",
    params: [["epochs", "Epochs", 10, 1, 1000], ["patch_size", "Patch size (px)", 64, 16, 1024]],
    choices: [["init", "Encoder start", [["simclr", "SimCLR-pretrained (latest)"], ["random", "Random"]]]],
    data: "tagged",
  },
  {
    kind: "train_seaclip",
    title: "Train SeaCLIP",
    text: "Trains on the latest CLIP pseudo-labels (run those first).",
    params: [["epochs", "Epochs", 10, 1, 1000], ["patch_size", "Patch size (px)", 64, 16, 1024]],
    data: "tagged",
  },
  {
    kind: "predict",
    title: "Predict",
    text: "Runs the active model on the project's images and stores a grid for each.",
    params: [],
    bools: [["skip_existing", "Skip images already predicted by this model", true]],
    data: "all",
  },
];

export async function actionsPanel(project) {
  const grid = h("div", { class: "action-grid" });
  for (const action of ACTIONS) {
    const btn = h("button", { class: "btn primary small", type: "button", "data-action": action.kind,
      "aria-label": `Start ${action.title}`, onclick: () => startJob(project, action) }, "Start…");
    grid.append(h("div", { class: "action-card" },
      h("strong", {}, action.title), h("p", {}, action.text), h("div", {}, btn)));
  }
  return h("section", { class: "card", "aria-labelledby": "actions-title" },
    h("h2", { id: "actions-title" }, "Train and predict"), grid);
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
  for (const [key, label, value, min, max] of action.params) {
    const id = `job-${key}`;
    inputs[key] = h("input", { type: "number", id, value: String(value), min: String(min), max: String(max), style: { width: "110px" } });
    fields.push(h("div", { class: "field" }, h("label", { for: id }, label), inputs[key]));
  }
  for (const [key, label, options] of action.choices || []) {
    const id = `job-${key}`;
    inputs[key] = h("select", { id }, options.map(([v, t]) => h("option", { value: v }, t)));
    fields.push(h("div", { class: "field" }, h("label", { for: id }, label), inputs[key]));
  }
  for (const [key, label, value] of action.bools || []) {
    const id = `job-${key}`;
    inputs[key] = h("input", { type: "checkbox", id, checked: value });
    fields.push(h("label", { class: "inline-field", for: id }, inputs[key], label));
  }
  const dataText = action.data === "tagged"
    ? `${stats.tagged} tagged image${stats.tagged === 1 ? "" : "s"} of ${stats.total}`
    : `all ${stats.total} image${stats.total === 1 ? "" : "s"}`;
  const perClass = project.classList.map((c, i) => `${c.name} ${stats.perClass[i] ?? 0}`).join(" · ");
  let model = null;
  if (action.kind === "predict") model = await activeModel(project);
  const dl = h("dl", { class: "summary" },
    h("dt", {}, "Job"), h("dd", {}, action.title),
    h("dt", {}, "Project"), h("dd", {}, project.name),
    h("dt", {}, "Data"), h("dd", { id: "job-data" }, dataText),
    action.data === "tagged" ? [h("dt", {}, "Tags"), h("dd", {}, perClass)] : null,
    h("dt", {}, "Grid"), h("dd", {}, `${project.rows} × ${project.cols} patches per image`),
    h("dt", {}, "Classes"), h("dd", {}, project.classList.map((c) => c.name).join(", ")),
    action.kind === "predict" ? [h("dt", {}, "Model"), h("dd", {}, model ? `${{ seafeats: "SeaFeats", seaclip: "SeaCLIP", ensemble: "Ensemble" }[model.kind] || model.kind} #${model.id} (active)` : "the project's active model (none yet: promote one on the Models screen)")] : null,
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
    toast(`Job #${job.id} queued: ${action.title}`, "ok");
    // The jobs screen shows it at once, before the event stream reports it.
    window.dispatchEvent(new CustomEvent("seagrass:job", { detail: job }));
    if (!location.hash.endsWith("/jobs")) navigate(`/p/${project.id}/jobs`);
  } catch (err) {
    const existing = err instanceof ApiError ? err.problem?.existing_job : null;
    toast(existing ? `${err.message} (job #${existing.id})` : err.message, "bad");
  }
}

async function activeModel(project) {
  try {
    const list = await modelVersions(project.id, { fresh: true });
    return latestActive(list);
  } catch {
    return null;
  }
}
