// Shared client state: the signed-in user and the current project (cached per id).

import { api } from "./api.js";
import { classCodes } from "./palette.js";

export const session = { me: null };
let cached = null;

export function navigate(path, { replace = false } = {}) {
  const target = `#${path}`;
  if (location.hash === target) {
    window.dispatchEvent(new HashChangeEvent("hashchange"));
    return;
  }
  if (replace) {
    history.replaceState(null, "", target);
    window.dispatchEvent(new HashChangeEvent("hashchange"));
  } else location.hash = target;
}

/** Classes with colour and a unique short code (the letter drawn in grid cells). */
export function decorate(project) {
  const list = project.classes || [];
  const codes = classCodes(list.map((c) => c.name));
  project.classList = list.map((c, i) => ({
    index: i,
    name: c.name,
    colour: c.colour, // the server gives every class one
    code: codes[i],
  }));
  project.rows = project.grid_rows ?? project.rows ?? project.grid?.rows;
  project.cols = project.grid_cols ?? project.cols ?? project.grid?.cols;
  return project;
}

export async function loadProject(id, { fresh = false } = {}) {
  if (!fresh && cached && cached.id === id) return cached;
  const project = decorate(await api.get(`/projects/${id}`));
  cached = project;
  return project;
}

export function invalidateProject() {
  cached = null;
}

export function afterLogin(me) {
  session.me = me;
  const next = sessionStorage.getItem("seagrass.after-login");
  sessionStorage.removeItem("seagrass.after-login");
  navigate(next && next !== "/login" ? next : "/projects");
}
