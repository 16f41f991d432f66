// Project settings, Webhooks: addresses that Seagrass tells when something happens in the
// project (images predicted, a training finished, a model promoted, an export ready).
// Project admins add one (its signing secret is shown once), see whether each is active
// or paused and why, read its last deliveries, send a test, resume, rotate the secret
// and delete.

import { api } from "./api.js";
import { h, clear, toast, dialog, showOnce, fmtTime, stateBadge } from "./ui.js";

const EVENTS = [
  ["images.predicted", "Images predicted", "a model finished predicting the project's images"],
  ["training.finished", "Training finished", "with its outcome: succeeded or failed, promoted or kept"],
  ["model.promoted", "Model promoted", "a model became the one that serves the project"],
  ["export.ready", "Export ready", "an export file can be downloaded"],
];
const EVENT_NAMES = Object.fromEntries(EVENTS.map(([key, name]) => [key, name]));
EVENT_NAMES.ping = "Test";
const DELIVERIES_SHOWN = 10;

const SECRET_NOTE =
  "Copy this secret now and keep it with the system that receives the events: it is shown only this once. " +
  "Every delivery carries an X-Seagrass-Signature header, “sha256=” followed by the HMAC-SHA256 of the request body " +
  "made with this secret, so the receiver can check that the message came from here. Lost it? Press “New secret”.";

function cleanMessage(message) {
  // Validation errors name the field; the form already says which one it is.
  return String(message).replace(/^body\.\w+: (Value error, )?/, "");
}

export async function webhooksCard(project) {
  const base = `/projects/${project.id}/webhooks`;
  const card = h("section", { class: "card", id: "webhooks", "aria-labelledby": "sec-webhooks", style: { marginTop: "16px" } },
    h("h2", { id: "sec-webhooks" }, "Webhooks"),
    h("p", { class: "muted small" },
      "Tell another system when something happens in this project: Seagrass sends a small signed JSON message (a POST) to each address below. " +
      "A failed delivery is tried again a few times, waiting longer each time; a webhook that keeps failing is paused until you resume it."));
  const list = h("div", { id: "webhook-list" });

  const draw = async () => {
    let hooks = [];
    try {
      hooks = await api.get(base);
    } catch (err) {
      clear(list);
      list.append(h("p", { class: "error-box", role: "alert" }, `Could not load the webhooks: ${err.message}. Reload the page to try again.`));
      return;
    }
    // Rows (with their deliveries) are built before the old ones go, so the list is never
    // empty while it reloads.
    const rows = await Promise.all(hooks.map(hookRow));
    clear(list);
    if (!hooks.length) list.append(h("p", { class: "empty" }, "No webhooks yet. Add an address below to be told of events."));
    list.append(...rows);
  };

  const act = async (label, run) => {
    try {
      await run();
    } catch (err) {
      toast(`${label} failed: ${err.message}`, "bad");
    }
    await draw();
  };

  async function hookRow(hook) {
    const paused = hook.state === "paused";
    const deliveries = h("div", { class: "webhook-deliveries" });
    const row = h("article", { class: "webhook", "data-webhook": String(hook.id), "aria-label": `Webhook to ${hook.url}` },
      h("div", { class: "row" },
        // Paused stands out: nothing reaches the receiver until someone acts.
        h("span", { class: `badge ${paused ? "warn" : "ok"}` }, hook.state),
        h("span", { class: "mono webhook-url" }, hook.url)),
      h("p", { class: "small muted" }, `Told of: ${hook.events.map((e) => EVENT_NAMES[e] || e).join(", ")}`),
      paused
        ? h("p", { class: "notice small", role: "status" },
          h("b", {}, "Paused: nothing is sent to this address. "),
          `${hook.paused_reason || "It failed too often."} Fix the receiver, then press “Resume”.`)
        : null,
      h("div", { class: "row" },
        paused
          ? h("button", { type: "button", class: "btn small primary", onclick: () => act("Resume", async () => {
            await api.post(`${base}/${hook.id}/resume`);
            toast("Webhook resumed: new events will be sent to it again", "ok");
          }) }, "Resume")
          : h("button", { type: "button", class: "btn small", onclick: () => act("Test", async () => {
            await api.post(`${base}/${hook.id}/test`);
            toast("Test delivery queued: its result appears under “Last deliveries” in a few seconds", "ok");
            window.setTimeout(draw, 3000);
          }) }, "Send test"),
        h("button", { type: "button", class: "btn small ghost", onclick: () => act("New secret", async () => {
          const sure = await dialog({ title: "Make a new secret?",
            body: h("p", {}, "The old secret stops working at once: the receiver must be given the new one."),
            buttons: [{ label: "Cancel", value: false }, { label: "Make new secret", value: true, primary: true }] });
          if (!sure) return;
          const made = await api.post(`${base}/${hook.id}/rotate-secret`);
          await showOnce("New webhook secret", made.secret, SECRET_NOTE);
        }) }, "New secret"),
        h("button", { type: "button", class: "btn small ghost danger", "aria-label": `Delete webhook to ${hook.url}`, onclick: () => act("Delete", async () => {
          const sure = await dialog({ title: "Delete this webhook?",
            body: h("p", {}, `Nothing more is sent to ${hook.url}, and its delivery log is removed.`),
            buttons: [{ label: "Cancel", value: false }, { label: "Delete", value: true, primary: true }] });
          if (!sure) return;
          await api.del(`${base}/${hook.id}`);
          toast("Webhook deleted", "ok");
        }) }, "Delete")),
      h("h3", { class: "small" }, "Last deliveries"),
      deliveries);
    await drawDeliveries(hook, deliveries);
    return row;
  }

  async function drawDeliveries(hook, box) {
    let items = [];
    try {
      items = await api.get(`${base}/${hook.id}/deliveries`, { query: { limit: DELIVERIES_SHOWN } });
    } catch (err) {
      box.append(h("p", { class: "muted small" }, `Could not load the deliveries: ${err.message}`));
      return;
    }
    if (!items.length) {
      box.append(h("p", { class: "muted small" }, "Nothing sent yet. Press “Send test” to check the receiver."));
      return;
    }
    const body = h("tbody");
    for (const d of items) {
      const answer = d.error || (d.response_status ? `answered HTTP ${d.response_status}` : "");
      const when = d.status === "retrying" && d.next_attempt_at ? ` · next try ${fmtTime(d.next_attempt_at)}` : "";
      body.append(h("tr", {},
        h("td", {}, fmtTime(d.last_attempt_at || d.created_at)),
        h("td", {}, EVENT_NAMES[d.event] || d.event),
        h("td", {}, stateBadge(d.status)),
        h("td", { class: "num" }, String(d.attempts)),
        h("td", { class: "small" }, answer + when)));
    }
    box.append(h("table", { class: "data" },
      h("thead", {}, h("tr", {}, h("th", {}, "When"), h("th", {}, "Event"), h("th", {}, "Status"),
        h("th", { class: "num" }, "Tries"), h("th", {}, "Answer"))),
      body));
  }

  // ---- add
  const url = h("input", { type: "text", id: "wh-url", inputmode: "url", maxlength: "2000", autocomplete: "off",
    placeholder: "https://example.org/hooks/seagrass", style: { flex: "1", minWidth: "260px" } });
  const boxes = EVENTS.map(([key, name, what]) => {
    const box = h("input", { type: "checkbox", value: key, id: `wh-ev-${key}`, checked: true });
    return { box, label: h("label", { class: "row small", for: `wh-ev-${key}`, style: { gap: "6px" } }, box, h("span", {}, h("b", {}, name), ` (${what})`)) };
  });
  const errorBox = h("div", { class: "error-box", role: "alert", hidden: true });
  const form = h("form", { id: "webhook-add", novalidate: true, style: { marginTop: "12px" } },
    h("h3", { class: "small" }, "Add a webhook"),
    h("div", { class: "field" }, h("label", { for: "wh-url" }, "Address (http:// or https://) that receives the events"),
      h("div", { class: "row" }, url)),
    h("fieldset", { class: "field" }, h("legend", { class: "small" }, "Events to send"), ...boxes.map((b) => b.label)),
    errorBox,
    h("div", { class: "row end" }, h("button", { type: "submit", class: "btn primary small" }, "Add webhook")));
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    errorBox.hidden = true;
    const events = boxes.filter((b) => b.box.checked).map((b) => b.box.value);
    const problem = !url.value ? "Give the address that receives the events." : !events.length ? "Choose at least one event to send." : "";
    if (problem) {
      errorBox.textContent = problem;
      errorBox.hidden = false;
      return;
    }
    try {
      const made = await api.post(base, { url: url.value, events });
      url.value = "";
      await draw();
      await showOnce("Webhook added: its secret", made.secret, SECRET_NOTE);
    } catch (err) {
      errorBox.textContent = `That address was not added: ${cleanMessage(err.message)}`;
      errorBox.hidden = false;
    }
  });

  card.append(list, form);
  await draw();
  return card;
}
