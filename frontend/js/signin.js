// Sign in with email and password; the server sets the session and CSRF cookies.

import { api, ApiError, csrfToken } from "./api.js";
import { h, LOGO } from "./ui.js";
import { afterLogin, session } from "./state.js";

export async function render(root) {
  document.body.classList.add("signin-page");
  // Already signed in (e.g. arrived through a one-time login link): go straight on.
  try {
    const me = csrfToken() ? await api.get("/auth/me") : null;
    if (me) {
      afterLogin(me);
      return;
    }
  } catch {
    /* not signed in */
  }
  const error = h("div", { class: "error-box", role: "alert", hidden: true });
  const email = h("input", { type: "email", id: "email", name: "email", autocomplete: "username", required: true });
  const password = h("input", { type: "password", id: "password", name: "password", autocomplete: "current-password", required: true });
  const submit = h("button", { class: "btn primary", type: "submit", style: { width: "100%", padding: "11px" } }, "Sign in");
  const form = h("form", { class: "card", novalidate: true, "aria-labelledby": "signin-title" },
    h("h1", { id: "signin-title", class: "sr-only" }, "Sign in"),
    h("div", { class: "field" }, h("label", { for: "email" }, "Email"), email),
    h("div", { class: "field" }, h("label", { for: "password" }, "Password"), password),
    error,
    h("div", { style: { marginTop: "14px" } }, submit),
    h("p", { class: "muted small", style: { marginTop: "14px", marginBottom: 0 } },
      "Invited? Open the one-time link you were sent and set your password. Forgot it? Ask an admin for a new sign-in link (on the server: ",
      h("code", {}, "seagrass login-link --email you@example.org"), ")."),
  );
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    error.hidden = true;
    if (!email.value || !password.value) {
      error.textContent = "Enter your email and password.";
      error.hidden = false;
      return;
    }
    submit.disabled = true;
    submit.textContent = "Signing in…";
    try {
      const res = await api.post("/auth/login", { email: email.value.trim(), password: password.value });
      session.me = res.user;
      const me = await api.get("/auth/me").catch(() => res.user);
      afterLogin(me);
    } catch (err) {
      error.textContent = err instanceof ApiError && err.status === 401 ? "Wrong email or password." : err.message;
      error.hidden = false;
      submit.disabled = false;
      submit.textContent = "Sign in";
      password.select();
    }
  });
  root.append(h("div", { class: "signin-wrap" },
    h("div", { class: "signin" },
      h("div", { class: "brand" }, LOGO(), h("span", {}, "Seagrass survey")),
      h("p", { class: "tagline" }, "Tag survey photos, review patch maps, estimate cover."),
      form,
    ),
  ));
  email.focus();
  return () => document.body.classList.remove("signin-page");
}
