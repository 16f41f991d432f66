// The Models screen's version actions beside its render: promote or roll back a version,
// start its evaluation, download it as ONNX, and show what serves afterwards. `page` is the screen as they need it:
// {project, root, title(kind), versions(), load(selectId)}.

import { api, ApiError, request } from "./api.js";
import { h, toast, confirmRun, dialog } from "./ui.js";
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

export async function rollBackVersion(page, v) {
  const { project, title } = page;
  const ok = await dialog({ title: `Roll back ${title(v.kind)}?`,
    body: h("p", {}, `Retires #${v.id} and reactivates the version that was active before it.`),
    buttons: [{ label: "Cancel", value: false }, { label: "Roll back", value: true, primary: true }] });
  if (!ok) return;
  try {
    const back = await api.post(`/projects/${project.id}/models/rollback`, { kind: v.kind });
    toast(`Rolled back: #${back.id} is active again`, "ok");
    await showServing(page);
    await page.load(back.id);
  } catch (err) {
    toast(err.message, "bad");
  }
}

/** Build (on first download) and save a version's ONNX file. */
export async function downloadOnnx(page, v, button) {
  const { project } = page;
  const label = button.textContent;
  button.disabled = true;
  button.textContent = "Preparing ONNX…";
  try {
    const res = await request("GET", `/projects/${project.id}/models/${v.id}/onnx`, { raw: true });
    if (!res.ok) throw new ApiError(res.status, await res.json().catch(() => null));
    const blob = await res.blob();
    const name = /filename="([^"]+)"/.exec(res.headers.get("content-disposition") || "")?.[1] || `model-${v.id}.onnx`;
    const url = URL.createObjectURL(blob);
    const link = h("a", { href: url, download: name, hidden: true });
    document.body.append(link);
    link.click();
    link.remove();
    setTimeout(() => URL.revokeObjectURL(url), 60_000);
    toast(`Saved ${name} (${(blob.size / 1e6).toFixed(1)} MB). Run it with onnxruntime: the grid, input size and classes are in its metadata.`, "ok");
  } catch (err) {
    toast(`The ONNX file could not be made: ${err.message}`, "bad");
  } finally {
    button.disabled = false;
    button.textContent = label;
  }
}
