// Project list: every project the user is a member of, with its classes and grid.

import { api, page } from "./api.js";
import { h } from "./ui.js";
import { decorate } from "./state.js";

export async function render(root) {
  const data = await api.get("/projects");
  const list = page(data).items.map(decorate);
  root.append(
    h("div", { class: "page-head" },
      h("div", { class: "grow" },
        h("h1", {}, "Projects"),
        h("p", {}, "Each project is one survey programme: its classes, patch grid and CLIP prompts."),
      ),
      h("a", { class: "btn primary", href: "#/projects/new" }, "New project"),
    ),
  );
  if (!list.length) {
    root.append(h("div", { class: "empty" },
      h("h2", {}, "No projects yet"),
      h("p", {}, "Create a project, upload a survey folder, tag each photo, and the models do the rest."),
      h("a", { class: "btn primary", href: "#/projects/new" }, "Create your first project"),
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
        count !== undefined ? h("span", {}, `${count} images`) : null,
        p.role ? h("span", {}, p.role) : null,
      ),
    ));
  }
  root.append(grid);
}
