// Create or edit a project: classes with colours, the patch grid, CLIP prompt sets, members.

import { api, page } from "./api.js";
import { h, clear, toast, dialog, showOnce, linkWarning } from "./ui.js";
import { classCodes, defaultColour } from "./palette.js";
import { invalidateProject, navigate, session } from "./state.js";
import { canCreateProjects, canInviteNewPeople, CREATE_PROJECT_HELP, INVITE_HELP } from "./permissions.js";
import { webhooksCard } from "./webhooks.js";
import { uiConfig } from "./uiconfig.js";

/** What the form sends: the project's fields as the API names them. */
function projectBody(state) {
  return {
    name: state.name.trim(),
    description: state.description,
    classes: state.classes.map((c) => ({ name: c.name.trim(), colour: c.colour.toUpperCase() })),
    grid_rows: state.rows,
    grid_cols: state.cols,
    prompts: state.prompts,
    unclassified_cells: state.unclassified,
  };
}

/** The new-project screen for a person who may not create projects: who can allow it. */
function showCreateRefused(root) {
  root.append(h("div", { class: "page-head" }, h("div", { class: "grow" }, h("h1", {}, "New project"))),
    h("div", { class: "card" }, h("p", { class: "notice", id: "create-refused" }, CREATE_PROJECT_HELP),
      h("p", {}, h("a", { class: "btn", href: "#/projects" }, "Back to your projects"))));
}

export async function render(root, ctx) {
  const existing = ctx.project;
  if (!existing && !canCreateProjects(session.me)) {
    showCreateRefused(root);
    return;
  }
  const config = await uiConfig();
  if (!ctx.isCurrent()) return; // another screen was opened while the defaults loaded
  const maxGrid = config.grid.max;
  const state = {
    name: existing?.name ?? "",
    description: existing?.description ?? "",
    classes: (existing?.classes ?? config.default_classes).map((c) => ({ name: c.name, colour: c.colour })),
    rows: existing?.rows ?? config.grid.default_rows,
    cols: existing?.cols ?? config.grid.default_cols,
    prompts: structuredClone(existing?.prompts ?? config.default_prompts),
    unclassified: Boolean(existing?.unclassified_cells),
  };

  root.append(h("div", { class: "page-head" },
    h("div", { class: "grow" },
      existing ? h("div", { class: "crumbs" }, existing.name) : null,
      h("h1", {}, existing ? "Project settings" : "New project"),
      h("p", {}, "Classes, grid and prompts decide what the models learn. Class 0 is always the background."),
    ),
  ));

  const errorBox = h("div", { class: "error-box", role: "alert", hidden: true });
  const nameInput = h("input", { type: "text", id: "p-name", value: state.name, required: true, maxlength: "200",
    oninput: (e) => { state.name = e.target.value; } });
  const descInput = h("textarea", { id: "p-desc", rows: "2", maxlength: "2000", oninput: (e) => { state.description = e.target.value; } }, state.description);

  // ---- classes
  const classBox = h("div", { id: "class-list" });
  const drawClasses = () => {
    clear(classBox);
    const codes = classCodes(state.classes.map((c) => c.name));
    state.classes.forEach((c, i) => {
      classBox.append(h("div", { class: "class-row" },
        h("span", { class: "idx", title: "Class index and key" }, String(i + 1)),
        h("input", { type: "color", value: c.colour, "aria-label": `Colour of class ${i + 1}`,
          oninput: (e) => { c.colour = e.target.value; } }),
        h("input", { type: "text", value: c.name, "aria-label": `Name of class ${i + 1}`, maxlength: "100",
          oninput: (e) => { c.name = e.target.value; }, onchange: drawClasses }),
        h("span", { class: "chip", title: "Letter drawn in grid cells" }, codes[i]),
        i === 0
          ? h("span", { class: "muted small" }, "background")
          : h("button", { type: "button", class: "btn ghost small", "aria-label": `Remove class ${c.name}`,
            onclick: () => { state.classes.splice(i, 1); drawClasses(); } }, "Remove"),
      ));
    });
  };
  drawClasses();
  const addClass = h("button", { type: "button", class: "btn small", onclick: () => {
    state.classes.push({ name: `Class ${state.classes.length}`, colour: defaultColour(state.classes.length, config.palette) });
    drawClasses();
    classBox.querySelector(".class-row:last-child input[type=text]")?.select();
  } }, "Add class");

  // ---- grid
  const preview = h("div", { class: "grid-preview", "aria-hidden": "true" });
  const drawPreview = () => {
    clear(preview);
    preview.style.gridTemplateColumns = `repeat(${state.cols}, 1fr)`;
    preview.style.gridTemplateRows = `repeat(${state.rows}, 1fr)`;
    for (let i = 0; i < state.rows * state.cols; i++) preview.append(h("span"));
  };
  drawPreview();
  const num = (id, key, label) => h("div", { class: "field" },
    h("label", { for: id }, label),
    h("input", { type: "number", id, min: "1", max: String(maxGrid), value: String(state[key]), style: { width: "90px" },
      oninput: (e) => { const v = Number(e.target.value); if (v >= 1 && v <= maxGrid) { state[key] = Math.round(v); drawPreview(); } } }),
  );

  // ---- prompts
  const promptBox = h("div");
  const drawPrompts = () => {
    clear(promptBox);
    for (const key of Object.keys(state.prompts)) {
      const id = `prompts-${key.replace(/\W/g, "_")}`;
      promptBox.append(h("div", { class: "field" },
        h("label", { for: id }, key, h("span", { class: "hint" }, " · one prompt per line")),
        h("textarea", { id, rows: String(Math.min(7, Math.max(3, state.prompts[key].length))),
          oninput: (e) => { state.prompts[key] = e.target.value.split("\n").map((s) => s.trim()).filter(Boolean); } },
          state.prompts[key].join("\n")),
      ));
    }
  };
  drawPrompts();
  const addSet = h("button", { type: "button", class: "btn small", onclick: async () => {
    const input = h("input", { type: "text", id: "new-set", "aria-label": "Name of the prompt set (an outlier class name, e.g. Fish)" });
    const ok = await dialog({ title: "Add a prompt set", body: h("div", { class: "field" }, h("label", { for: "new-set" }, "Class the prompts describe"), input),
      buttons: [{ label: "Cancel", value: false }, { label: "Add", value: true, primary: true }] });
    const name = input.value.trim();
    if (ok && name && !state.prompts[name]) {
      state.prompts[name] = [`a photo of ${name.toLowerCase()}`];
      drawPrompts();
    }
  } }, "Add prompt set");

  const save = h("button", { type: "submit", class: "btn primary" }, existing ? "Save changes" : "Create project");
  const form = h("form", { novalidate: true },
    h("div", { class: "grid-2" },
      h("section", { class: "card", "aria-labelledby": "sec-about" },
        h("h2", { id: "sec-about" }, "About"),
        h("div", { class: "field" }, h("label", { for: "p-name" }, "Name"), nameInput),
        h("div", { class: "field" }, h("label", { for: "p-desc" }, "Description"), descInput),
        h("h2", { style: { marginTop: "8px" } }, "Patch grid"),
        h("div", { class: "row", style: { alignItems: "flex-start", gap: "20px" } },
          h("div", {}, num("p-rows", "rows", "Rows"), num("p-cols", "cols", "Columns")),
          h("div", { style: { flex: 1 } }, preview,
            h("p", { class: "muted small", style: { marginTop: "6px" } }, "DeepSeagrass uses 5 × 8; Global Wetlands 5 × 10; FloatyBoat 4 × 6.")),
        ),
      ),
      h("section", { class: "card", "aria-labelledby": "sec-classes" },
        h("h2", { id: "sec-classes" }, "Classes"),
        h("p", { class: "muted small" }, "Keys 1…N pick these classes while tagging and reviewing. Default colours are colour-blind safe (Okabe-Ito)."),
        existing ? h("p", { class: "notice small" }, "Renaming is safe; removing or reordering classes changes what existing labels mean.") : null,
        classBox, addClass,
        h("label", { class: "row small", style: { gap: "8px", marginTop: "12px", alignItems: "flex-start" } },
          h("input", { type: "checkbox", id: "p-unclassified", checked: state.unclassified,
            onchange: (e) => { state.unclassified = e.target.checked; } }),
          h("span", {}, h("b", {}, "Allow “Unclassified” cells"),
            " for cells a fish, the frame or murk hides: reviewers mark them with U; they are left out of training data, metrics and cover, and the cover report gives their share.")),
      ),
    ),
    h("section", { class: "card", "aria-labelledby": "sec-prompts", style: { marginTop: "16px" } },
      h("h2", { id: "sec-prompts" }, "CLIP prompt sets"),
      h("p", { class: "muted small" }, "SeaCLIP labels a training patch as seagrass when the most likely prompt is a seagrass prompt."),
      promptBox, addSet,
    ),
    errorBox,
    h("div", { class: "row end", style: { marginTop: "16px" } },
      h("a", { class: "btn", href: existing ? `#/p/${existing.id}/gallery` : "#/projects" }, "Cancel"), save),
  );
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    errorBox.hidden = true;
    const problem = validate(state);
    if (problem) {
      errorBox.textContent = problem;
      errorBox.hidden = false;
      return;
    }
    const body = projectBody(state);
    save.disabled = true;
    try {
      const saved = existing ? await api.patch(`/projects/${existing.id}`, body) : await api.post("/projects", body);
      invalidateProject();
      toast(existing ? "Project saved" : "Project created", "ok", { carry: true });
      navigate(existing ? `/p/${saved.id ?? existing.id}/gallery` : `/p/${saved.id}/upload`);
    } catch (err) {
      errorBox.textContent = err.message;
      errorBox.hidden = false;
    } finally {
      save.disabled = false;
    }
  });
  root.append(form);
  if (existing) root.append(await membersCard(existing));
  // Webhooks carry signing secrets and outside addresses: project admins only.
  if (existing?.role === "admin") root.append(await webhooksCard(existing));
  nameInput.focus();
}

function validate(state) {
  if (!state.name.trim()) return "Give the project a name.";
  if (state.classes.length < 2) return "A project needs the background class and at least one more.";
  const names = state.classes.map((c) => c.name.trim().toLowerCase());
  if (names.some((n) => !n)) return "Every class needs a name.";
  if (new Set(names).size !== names.length) return "Class names must be different.";
  return "";
}

async function membersCard(project) {
  const card = h("section", { class: "card", "aria-labelledby": "sec-members", style: { marginTop: "16px" } },
    h("h2", { id: "sec-members" }, "Members"));
  const list = h("div");
  let members = [];
  const draw = async () => {
    clear(list);
    members = [];
    try {
      members = page(await api.get(`/projects/${project.id}/members`)).items;
    } catch (err) {
      list.append(h("p", { class: "muted" }, err.status === 403 ? "Only project admins see the member list." : err.message));
      return;
    }
    for (const m of members) {
      const who = m.user?.email ?? m.email ?? `user ${m.user_id}`;
      const uid = m.user_id ?? m.user?.id;
      const role = h("select", { "aria-label": `Role of ${who}` },
        ["viewer", "annotator", "admin"].map((r) => h("option", { value: r, selected: m.role === r }, r)));
      role.addEventListener("change", async () => {
        try {
          await api.patch(`/projects/${project.id}/members/${uid}`, { role: role.value });
          toast(`${who} is now ${role.value}`, "ok");
        } catch (err) {
          toast(err.message, "bad");
          role.value = m.role;
        }
      });
      list.append(h("div", { class: "member-row", "data-email": who.toLowerCase() },
        h("span", {}, who, uid === session.me?.id ? h("span", { class: "muted" }, " (you)") : null),
        role,
        h("button", { type: "button", class: "btn ghost small danger", "aria-label": `Remove ${who}`, onclick: async () => {
          try {
            await api.del(`/projects/${project.id}/members/${uid}`);
            draw();
          } catch (err) {
            toast(err.message, "bad");
          }
        } }, "Remove"),
      ));
    }
  };
  const email = h("input", { type: "email", id: "m-email", placeholder: "colleague@example.org" });
  const role = h("select", { id: "m-role", "aria-label": "Role" }, ["annotator", "viewer", "admin"].map((r) => h("option", { value: r }, r)));
  const mayInvite = canInviteNewPeople(session.me);
  const inviteBtn = mayInvite ? h("button", { type: "button", class: "btn small ghost" }, "Invite new person") : null;
  const add = h("form", { class: "row", style: { marginTop: "12px" } },
    h("label", { for: "m-email", class: "sr-only" }, "Email of the member to add or invite"), email, role,
    h("button", { type: "submit", class: "btn small" }, "Add member"), inviteBtn);
  const hint = mayInvite
    ? h("p", { class: "muted small" }, "Add member puts a person in the project. Invite also gives you a one-time link to pass on: a new person signs in with it to set their password; someone who already has an account is told to sign in as usual.")
    : h("p", { class: "notice small", id: "invite-refused" }, INVITE_HELP);
  const already = h("p", { class: "notice small", id: "already-member", role: "status", hidden: true });
  // A 409 for someone in the list this admin already sees: say so calmly, and point at
  // their row, rather than an error toast that reads as if nothing could be done.
  const refused = (err, address) => {
    const emailOf = (m) => (m.user?.email ?? m.email ?? "").toLowerCase();
    const known = members.find((m) => emailOf(m) === address.toLowerCase());
    if (err.status !== 409 || !known) {
      already.hidden = true;
      toast(err.message, "bad");
      return;
    }
    already.textContent = `${emailOf(known)} is already a member of this project, as ${known.role}. Nothing was sent. To give them another role, change it in their row above.`;
    already.hidden = false;
    list.querySelector(`.member-row[data-email="${CSS.escape(emailOf(known))}"] select`)?.focus();
  };
  add.addEventListener("submit", async (e) => {
    e.preventDefault();
    if (!email.value.trim()) return;
    try {
      const address = email.value.trim();
      await api.post(`/projects/${project.id}/members`, { email: address, role: role.value });
      email.value = "";
      already.hidden = true;
      toast(`${address} is now a member (${role.value})`, "ok");
      draw();
    } catch (err) {
      refused(err, email.value.trim());
    }
  });
  inviteBtn?.addEventListener("click", async () => {
    const address = email.value.trim();
    if (!address) {
      email.focus();
      return;
    }
    try {
      const made = await api.post(`/projects/${project.id}/invites`, { email: address, role: role.value });
      email.value = "";
      already.hidden = true;
      draw();
      await showOnce(`Invitation for ${address}`, made.login_link.url,
        "Send this link to them privately; it is shown only now. A new person signs in with it once, to set their password; someone who already has an account is told to sign in as usual.",
        linkWarning(made.login_link));
    } catch (err) {
      refused(err, address);
    }
  });
  card.append(list, add, already, hint);
  await draw();
  return card;
}
