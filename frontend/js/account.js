// Your account: set or change your password, API tokens (optionally expiring), and for
// site admins the user list: sign-in links (to reset a password) and deactivation.

import { api, ApiError, page } from "./api.js";
import { h, clear, copyRow, linkWarning, showOnce, toast, fmtTime } from "./ui.js";
import { loadProject, navigate, session } from "./state.js";

const SAVED = "Password saved: from now on, sign in with your email and this password.";

/** After a first password (or one set through a sign-in link): on to the project the
 * invitation was for, the only project there is, or Projects, saying what comes next. */
async function goOn(projectId) {
  let target = projectId;
  let count = 0;
  if (!target) {
    const list = page(await api.get("/projects").catch(() => [])).items;
    count = list.length;
    if (count === 1) target = list[0].id;
  }
  const project = target ? await loadProject(target).catch(() => null) : null;
  if (project) {
    const which = projectId ? "the project you were invited to" : "your project";
    toast(`${SAVED} This is ${project.name}, ${which}: the screen below says what comes next.`, "ok", { sticky: true });
    navigate(`/p/${project.id}/gallery`);
    return;
  }
  toast(count ? `${SAVED} Open a project below to start.` : SAVED, "ok", { sticky: true });
  navigate("/projects");
}

function passwordCard(me, wantsPassword, projectId) {
  const hasPassword = me.has_password !== false;
  const error = h("div", { class: "error-box", role: "alert", hidden: true });
  const current = h("input", { type: "password", id: "pw-current", autocomplete: "current-password" });
  const next = h("input", { type: "password", id: "pw-new", autocomplete: "new-password", minlength: 8, required: true });
  const again = h("input", { type: "password", id: "pw-again", autocomplete: "new-password", required: true });
  const submit = h("button", { type: "submit", class: "btn primary" }, hasPassword ? "Change password" : "Set password");
  const form = h("form", { class: "card", "aria-labelledby": "sec-password", novalidate: true },
    h("h2", { id: "sec-password" }, hasPassword ? "Password" : "Set a password"),
    !hasPassword || wantsPassword
      ? h("p", { class: hasPassword ? "muted" : "notice" }, hasPassword
        ? "Choose a new password."
        : "You signed in with a one-time link. Set a password now so you can sign in again.")
      : null,
    hasPassword ? h("div", { class: "field" }, h("label", { for: "pw-current" }, "Current password"), current) : null,
    h("div", { class: "field" }, h("label", { for: "pw-new" }, "New password (at least 8 characters)"), next),
    h("div", { class: "field" }, h("label", { for: "pw-again" }, "New password again"), again),
    error, submit);
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    error.hidden = true;
    const problem = next.value.length < 8 ? "The new password needs at least 8 characters."
      : next.value !== again.value ? "The two new passwords differ." : "";
    if (problem) {
      error.textContent = problem;
      error.hidden = false;
      return;
    }
    submit.disabled = true;
    try {
      const body = { new_password: next.value };
      if (hasPassword) body.current_password = current.value;
      await api.post("/auth/password", body);
      me.has_password = true;
      for (const input of [current, next, again]) input.value = "";
      // Arrived by a one-time link: nothing more to do here.
      if (!hasPassword || wantsPassword) {
        await goOn(projectId);
        return;
      }
      toast("Password saved. Other browsers signed in as you were signed out.", "ok");
    } catch (err) {
      error.textContent = err.message;
      error.hidden = false;
    } finally {
      submit.disabled = false;
    }
  });
  return form;
}

function docsLink() {
  return h("a", { href: "/api/docs", target: "_blank", rel: "noopener" }, "The API documentation");
}

/** A ready curl line that predicts one photo with ``token``: the first thing a script does. */
function predictExample(token) {
  const line = `curl -H "Authorization: Bearer ${token}" -F file=@photo.jpg -F project_id=PROJECT_ID ${location.origin}/api/v1/predict`;
  return h("div", {},
    h("p", { class: "small" }, "To try it, predict the seagrass cover of one photo from a terminal: put your photo's name in place of photo.jpg, and the project's number (in its address, #/p/NUMBER/…) in place of PROJECT_ID."),
    copyRow("A curl line for predict", line),
    h("p", { class: "muted small" }, docsLink(), " describes the answer and every other call."));
}

function tokensCard() {
  const card = h("section", { class: "card", "aria-labelledby": "sec-tokens" },
    h("h2", { id: "sec-tokens" }, "API tokens for scripts and robots"),
    h("p", { class: "muted small" }, "A token lets a script, a camera or an underwater robot use the service as you, without your password: it sends the token as 'Authorization: Bearer <token>'. ",
      docsLink(), " lists everything a script can do, and you can try each call there. An account holds a limited number of live tokens: revoke those you no longer use."));
  const list = h("div");
  const draw = async () => {
    clear(list);
    const tokens = await api.get("/auth/tokens");
    for (const t of tokens.filter((x) => !x.revoked_at)) {
      const expiry = t.expires_at ? `expires ${fmtTime(t.expires_at)}` : "no expiry";
      list.append(h("div", { class: "member-row" },
        h("span", {}, h("code", {}, `${t.prefix}…`), ` ${t.name || "(no name)"} · ${expiry}`),
        h("button", { type: "button", class: "btn ghost small danger", "aria-label": `Revoke token ${t.name || t.prefix}`, onclick: async () => {
          await api.del(`/auth/tokens/${t.id}`);
          draw();
        } }, "Revoke")));
    }
    if (!list.children.length) list.append(h("p", { class: "muted" }, "No tokens."));
  };
  const name = h("input", { type: "text", id: "tok-name", placeholder: "AUV camera", maxlength: 200 });
  const expiry = h("select", { id: "tok-expiry", "aria-label": "Token expiry" },
    [["30", "30 days"], ["90", "90 days"], ["365", "1 year"], ["", "never"]].map(([v, l]) => h("option", { value: v }, l)));
  const form = h("form", { class: "row", style: { marginTop: "12px" } },
    h("label", { for: "tok-name", class: "sr-only" }, "Token name"), name, expiry,
    h("button", { type: "submit", class: "btn small" }, "New token"));
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    try {
      const made = await api.post("/auth/tokens", { name: name.value.trim(), expires_in_days: expiry.value ? Number(expiry.value) : null });
      name.value = "";
      await draw();
      await showOnce("Your new API token", made.token, "It is shown once: copy it now.", predictExample(made.token));
    } catch (err) {
      toast(err.message, "bad");
    }
  });
  card.append(list, form);
  draw().catch((err) => list.append(h("p", { class: "error-box" }, err.message)));
  return card;
}

function usersCard() {
  const card = h("section", { class: "card", "aria-labelledby": "sec-users" },
    h("h2", { id: "sec-users" }, "Users"),
    h("p", { class: "muted small" }, "A sign-in link lets someone in once: to set a first password (people added to a project without an account have none yet) or a new one they forgot. Each new link, and each password change, makes older links stop working. A deactivated user's sessions and tokens stop at once. Allow projects lets a user create projects of their own (site admins always can)."));
  const list = h("div");
  const draw = async () => {
    clear(list);
    for (const u of await api.get("/users")) {
      const self = u.id === session.me?.id;
      list.append(h("div", { class: "member-row", "data-user": u.email },
        h("span", {}, u.email, u.is_admin ? h("span", { class: "muted" }, " (site admin)") : null,
          u.is_active ? null : h("span", { class: "chip" }, " deactivated"),
          u.is_active && u.has_password === false
            ? h("span", { class: "chip", title: "Their account was made for them: a sign-in link lets them set a password." }, " no password yet")
            : null),
        h("button", { type: "button", class: "btn ghost small", "aria-label": `Sign-in link for ${u.email}`, disabled: !u.is_active, onclick: async () => {
          try {
            const link = await api.post(`/users/${u.id}/login-link`, {});
            await showOnce(`Sign-in link for ${u.email}`, link.url, `It works once, until ${fmtTime(link.expires_at)}. Pass it on privately.`, linkWarning(link));
          } catch (err) {
            toast(err.message, "bad");
          }
        } }, "Sign-in link"),
        h("span", { class: "member-actions" }, u.is_admin ? null : h("button", {
          type: "button",
          class: "btn ghost small",
          "aria-label": `${u.may_create_projects ? "Stop" : "Allow"} projects for ${u.email}`,
          "aria-pressed": String(Boolean(u.may_create_projects)),
          onclick: async () => {
            try {
              await api.patch(`/users/${u.id}`, { may_create_projects: !u.may_create_projects });
              toast(u.may_create_projects ? `${u.email} can no longer create projects` : `${u.email} can now create projects`, "ok");
              draw();
            } catch (err) {
              toast(err.message, "bad");
            }
          },
        }, u.may_create_projects ? "Stop projects" : "Allow projects"),
        self ? h("span", { class: "muted small" }, "you") : h("button", {
          type: "button",
          class: `btn ghost small ${u.is_active ? "danger" : ""}`,
          "aria-label": `${u.is_active ? "Deactivate" : "Reactivate"} ${u.email}`,
          onclick: async () => {
            try {
              await api.patch(`/users/${u.id}`, { is_active: !u.is_active });
              draw();
            } catch (err) {
              toast(err.message, "bad");
            }
          },
        }, u.is_active ? "Deactivate" : "Reactivate"))));
    }
  };
  card.append(list);
  draw().catch((err) => list.append(h("p", { class: "error-box" }, err instanceof ApiError ? err.message : String(err))));
  return card;
}

export async function render(root) {
  session.me ??= await api.get("/auth/me");
  const me = session.me;
  const query = new URLSearchParams(location.hash.split("?")[1] || "");
  const wantsPassword = query.has("set-password");
  const projectId = /^\d+$/.test(query.get("project") || "") ? Number(query.get("project")) : null;
  root.append(h("div", { class: "page-head" }, h("h1", {}, "Your account"), h("p", { class: "muted" }, me.email)));
  root.append(passwordCard(me, wantsPassword, projectId), tokensCard());
  if (me.is_admin) root.append(usersCard());
  if (wantsPassword || me.has_password === false) root.querySelector("#pw-new")?.focus();
}
