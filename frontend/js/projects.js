// Project list: every project the user is a member of, with its classes and grid.

import { api, page } from "./api.js";
import { h } from "./ui.js";
import { decorate, session } from "./state.js";
import { canCreateProjects, CREATE_PROJECT_HELP } from "./permissions.js";
import { plural } from "./words.js";

export async function render(root) {
  const data = await api.get("/projects");
  const list = page(data).items.map(decorate);
  const mayCreate = canCreateProjects(session.me);
  const newButton = (text) => (mayCreate
    ? h("a", { class: "btn primary", href: "#/projects/new" }, text)
    : h("p", { class: "notice", id: "create-refused" }, CREATE_PROJECT_HELP));
  root.append(
    h("div", { class: "page-head" },
      h("div", { class: "grow" },
        h("h1", {}, "Projects"),
        h("p", {}, "Each project is one survey programme: its classes, patch grid and CLIP prompts."),
      ),
      mayCreate ? newButton("New project") : null,
    ),
  );
  if (!mayCreate && list.length) root.append(newButton(""));
  if (!list.length) {
    root.append(h("div", { class: "empty" },
      h("h2", {}, "No projects yet"),
      mayCreate
        ? h("p", {}, "Create a project, upload a survey folder, tag each photo, and the models do the rest.")
        : h("p", {}, "You are not a member of any project yet: a project's admin can add you."),
      newButton("Create your first project"),
    ));
    return;
  }
  const grid = h("div", { class: "project-grid" });
  for (const p of list) {
    const count = p.image_count ?? p.images_count ?? p.n_images;
    grid.append(h("a", { class: "card project-card", href: `#/p/${p.id}/gallery`, "data-project-id": String(p.id) },
      h("h2", { style: { margin: 0 } }, p.name),
      p.description ? h("p", { class: "muted small", style: { margin: 0 } }, p.description) : null,
      h("div", { class: "classes" }, p.classList.map((c) =>
        h("span", { class: "chip" }, h("span", { class: "dot", style: { background: c.colour } }), c.name))),
      h("div", { class: "meta" },
        h("span", {}, `Grid ${p.rows} × ${p.cols}`),
        count !== undefined ? h("span", {}, plural(count, "image")) : null,
        p.role ? h("span", {}, p.role) : null,
      ),
    ));
  }
  root.append(grid);
}
