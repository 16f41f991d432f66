// App shell: header, project navigation and the hash router. Each screen module exports
// render(root, ctx) and may return a cleanup function that runs when the route changes.

import { api, ApiError, csrfToken, setUnauthorizedHandler } from "./api.js";
import { h, clear, LOGO, toast, clearScreenToasts } from "./ui.js";
import { loadProject, invalidateProject, session, navigate } from "./state.js";
import * as signin from "./signin.js";
import * as projects from "./projects.js";
import * as projectEdit from "./project-edit.js";
import * as upload from "./upload.js";
import * as gallery from "./gallery.js";
import * as review from "./review.js";
import * as jobs from "./jobs.js";
import * as models from "./models.js";
import * as cover from "./cover.js";
import * as surveys from "./surveys.js";
import * as account from "./account.js";
import { retrainNotice } from "./retrain-notice.js";

const ROUTES = [
  { re: /^\/login$/, screen: signin, public: true, title: "Sign in" },
  { re: /^\/projects$/, screen: projects, title: "Projects" },
  { re: /^\/account(?:\?.*)?$/, screen: account, title: "Your account" },
  { re: /^\/projects\/new$/, screen: projectEdit, title: "New project" },
  { re: /^\/p\/(\d+)\/settings$/, screen: projectEdit, keys: ["pid"], nav: "settings", title: "Project settings" },
  { re: /^\/p\/(\d+)\/upload$/, screen: upload, keys: ["pid"], nav: "upload", title: "Upload" },
  { re: /^\/p\/(\d+)(?:\/gallery)?$/, screen: gallery, keys: ["pid"], nav: "gallery", title: "Gallery" },
  { re: /^\/p\/(\d+)\/review(?:\/(\d+))?$/, screen: review, keys: ["pid", "imageId"], nav: "review", title: "Review", full: true },
  { re: /^\/p\/(\d+)\/jobs$/, screen: jobs, keys: ["pid"], nav: "jobs", title: "Jobs" },
  { re: /^\/p\/(\d+)\/models$/, screen: models, keys: ["pid"], nav: "models", title: "Models" },
  { re: /^\/p\/(\d+)\/surveys$/, screen: surveys, keys: ["pid"], nav: "surveys", title: "Sites and surveys" },
  { re: /^\/p\/(\d+)\/cover$/, screen: cover, keys: ["pid"], nav: "cover", title: "Cover report" },
];

const NAV = [
  ["gallery", "Gallery"],
  ["upload", "Upload"],
  ["review", "Review"],
  ["jobs", "Jobs"],
  ["models", "Models"],
  ["surveys", "Sites & surveys"],
  ["cover", "Cover report"],
  ["settings", "Settings"],
];

let cleanup = null;
// The retraining watcher of the project shown (its outcome banner sits under the header).
let stopNotice = null;
let renderToken = 0;

async function fetchMe() {
  // No CSRF cookie means no session: skip a request that could only answer 401.
  if (!csrfToken()) {
    session.me = null;
    return null;
  }
  try {
    session.me = await api.get("/auth/me");
  } catch (err) {
    if (err instanceof ApiError && (err.status === 401 || err.status === 403)) session.me = null;
    else throw err;
  }
  return session.me;
}

function header(project, nav) {
  const me = session.me;
  const bar = h("header", { class: "app-header" },
    h("a", { class: "brand", href: "#/projects", "aria-label": "Seagrass survey: all projects" }, LOGO(), h("span", {}, "Seagrass")),
  );
  if (project) {
    bar.append(h("span", { class: "project-name", title: project.name }, project.name));
    const navEl = h("nav", { class: "app-nav", "aria-label": "Project" });
    for (const [key, label] of NAV) {
      navEl.append(h("a", {
        href: `#/p/${project.id}/${key}`,
        "aria-current": nav === key ? "page" : null,
        "data-nav": key,
      }, label));
    }
    // At phone width the navigation folds into a menu button.
    const menuBtn = h("button", { class: "btn ghost small menu-btn", type: "button", id: "menu-btn",
      "aria-expanded": "false", "aria-controls": "app-nav", onclick: () => {
        const open = bar.classList.toggle("nav-open");
        menuBtn.setAttribute("aria-expanded", String(open));
      } }, "Menu");
    navEl.id = "app-nav";
    navEl.addEventListener("click", (e) => {
      if (e.target.closest("a")) {
        bar.classList.remove("nav-open");
        menuBtn.setAttribute("aria-expanded", "false");
      }
    });
    bar.append(menuBtn, navEl);
  }
  if (me) {
    bar.append(h("div", { class: "header-right" },
      h("a", { class: "user", href: "#/account", title: "Your account: password and API tokens" }, me.display_name || me.email || ""),
      h("button", { class: "btn ghost small", type: "button", onclick: signOut }, "Sign out"),
    ));
  }
  return bar;
}

async function signOut() {
  try {
    await api.post("/auth/logout", {});
  } catch {
    /* the session may already be gone */
  }
  session.me = null;
  invalidateProject();
  navigate("/login");
}

async function route() {
  const token = ++renderToken;
  // Messages of the screen being left no longer apply.
  clearScreenToasts();
  const path = (location.hash || "#/projects").slice(1) || "/projects";
  const found = ROUTES.map((r) => [r, r.re.exec(path)]).find(([, m]) => m);
  if (!found) {
    navigate("/projects", { replace: true });
    return;
  }
  const [spec, match] = found;
  const params = {};
  (spec.keys || []).forEach((k, i) => {
    if (match[i + 1] !== undefined) params[k] = Number(match[i + 1]);
  });
  if (spec.screen === review) review.markOpen();
  if (cleanup) {
    try {
      cleanup();
    } catch (err) {
      console.warn(err);
    }
    cleanup = null;
  }
  const shell = document.getElementById("shell");
  if (!spec.public && !session.me) {
    try {
      await fetchMe();
    } catch (err) {
      clear(shell).append(h("main", { id: "main" }, h("div", { class: "error-box" }, `The server did not answer: ${err.message}`)));
      return;
    }
    if (!session.me) {
      sessionStorage.setItem("seagrass.after-login", path);
      navigate("/login", { replace: true });
      return;
    }
  }
  let project = null;
  if (params.pid) {
    try {
      project = await loadProject(params.pid);
    } catch (err) {
      if (token !== renderToken) return;
      toast(err.status === 404 || err.status === 403 ? "That project does not exist or you are not a member." : err.message, "bad", { carry: true });
      navigate("/projects", { replace: true });
      return;
    }
  }
  if (token !== renderToken) return;
  document.title = `${spec.title}${project ? ` · ${project.name}` : ""} · Seagrass`;
  const main = h("main", { id: "main", class: spec.public ? "bare" : spec.full ? "full" : "", tabindex: "-1" });
  clear(shell);
  stopNotice?.();
  stopNotice = null;
  if (!spec.public) shell.append(header(project, spec.nav));
  if (project && !spec.public) {
    const [notice, stop] = retrainNotice(project);
    shell.append(notice);
    stopNotice = stop;
  }
  shell.append(main);
  const ctx = { params, project, me: session.me, navigate, token, isCurrent: () => token === renderToken };
  try {
    const result = await spec.screen.render(main, ctx);
    if (token === renderToken && typeof result === "function") cleanup = result;
    else if (typeof result === "function") result();
  } catch (err) {
    if (token !== renderToken) return;
    console.warn(err);
    main.append(h("div", { class: "error-box", role: "alert" }, err.message || String(err)));
  }
}

setUnauthorizedHandler(() => {
  if (!location.hash.startsWith("#/login")) {
    session.me = null;
    navigate("/login");
  }
});

window.addEventListener("hashchange", route);
// Module scripts run after the document is parsed.
route();
