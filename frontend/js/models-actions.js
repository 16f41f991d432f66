// The Models screen's version actions beside its render: promote a version, start its
// evaluation, and show what serves afterwards. `page` is the screen as they need it:
// {project, root, title(kind), versions(), load(selectId)}.

import { api } from "./api.js";
import { toast, confirmRun } from "./ui.js";
import { servingOf } from "./data.js";
import { navigate } from "./state.js";

/** The serving line of the Train panel, after a change of what serves. */
export async function showServing(page) {
  const serving = await servingOf(page.project.id).catch(() => null);
  const line = page.root.querySelector("#serving-label");
  if (serving && line) line.textContent = `Serving now: ${serving.label}`;
}

export async function promoteVersion(page, v) {
  const { project, title } = page;
  const active = page.versions().find((x) => x.kind === v.kind && x.status === "active");
  const ok = await confirmRun(`Promote ${title(v.kind)} #${v.id}?`, [
    ["Becomes active", `${title(v.kind)} #${v.id}`],
    ["Retired", active ? `#${active.id}` : "none"],
    ["Effect", "What serves the project changes: every image is predicted again, and the gallery, review, cover report and /predict show it"],
  ], null, "Promote");
  if (!ok) return;
  try {
    await api.post(`/projects/${project.id}/models/${v.id}/promote`, {});
    toast(`#${v.id} is now the active ${title(v.kind)} model`, "ok");
    await showServing(page);
    await page.load(v.id);
  } catch (err) {
    toast(err.message, "bad");
  }
}

export async function evaluateVersion(page, v) {
  const { project, title } = page;
  const ok = await confirmRun(`Evaluate #${v.id}`, [
    ["Model", `${title(v.kind)} #${v.id}`],
    ["Data", "reviewed cells of images this version was not trained on"],
  ], null, "Start evaluation");
  if (!ok) return;
  try {
    const job = await api.post(`/projects/${project.id}/jobs`, { kind: "evaluate", params: { model_version_id: v.id } });
    toast(`Evaluation queued as job #${job.id}`, "ok", { carry: true });
    navigate(`/p/${project.id}/jobs`);
  } catch (err) {
    toast(err.message, "bad");
  }
}
