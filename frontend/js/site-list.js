// The Sites card (every site with its images, surveys and transects, renamed or merged)
// and the Not placed yet card (the images with no site or no survey, and a way to set
// them with the gallery's metadata editor).

import { api } from "./api.js";
import { h, clear, dialog } from "./ui.js";
import { plural } from "./words.js";
import { loadImages } from "./data.js";
import { editMetadata } from "./metadata-edit.js";

const SHOWN = 40;

async function renameSite(project, site, known, say, refresh) {
  const input = h("input", { type: "text", id: "site-new-name", value: site.name, maxlength: 200 });
  const ok = await dialog({ title: `Rename the site “${site.name}”`,
    body: [h("div", { class: "field" }, h("label", { for: "site-new-name" }, "New name"), input),
      h("p", { class: "small muted" }, "Give the name of another site to merge the two: their images become one site in the cover report.")],
    buttons: [{ label: "Cancel", value: false }, { label: "Rename", value: true, primary: true }] });
  const name = input.value.trim();
  if (!ok) return;
  if (!name) {
    say("Not renamed: a site needs a name. To take images out of a site, empty their site in the gallery's metadata editor.", "bad");
    return;
  }
  if (name === site.name) {
    say(`Nothing changed: the site is already called “${name}”.`, "");
    return;
  }
  try {
    const out = await api.post(`/projects/${project.id}/sites/rename`, { name: site.name, new_name: name });
    await refresh();
    const merged = known.includes(name);
    say(`${merged ? `Merged the site “${site.name}” into “${name}”` : `Renamed the site “${site.name}” to “${name}”`} on ${plural(out.updated, "image")}. The cover report shows it under the new name.`, "ok");
  } catch (err) {
    say(`Site not renamed: ${err.message}.`, "bad");
  }
}

/** The card and draw(sites); `say(text, kind)` writes the screen's status line. */
export function sitesCard(project, { editable, say, refresh }) {
  const body = h("div");
  const card = h("section", { class: "card", "aria-labelledby": "sec-sites", id: "sites-card" },
    h("h2", { id: "sec-sites" }, "Sites"),
    h("p", { class: "small muted" }, "A site is a place you return to on each survey. Sites come from the metadata CSV, the upload's folders or the gallery's metadata editor."),
    body);
  const draw = (sites) => {
    clear(body);
    const named = sites.filter((s) => s.name != null);
    if (!named.length) {
      body.append(h("div", { class: "empty", id: "sites-empty" }, "No image has a site yet. Select images in the gallery and press “Site & survey…” to give them one, or upload a metadata CSV with a site column."));
      return;
    }
    const known = named.map((s) => s.name);
    body.append(h("div", { class: "chart-scroll", tabindex: 0, role: "region", "aria-label": "Sites (scrolls sideways)" },
      h("table", { class: "data stack-table", id: "site-list" },
        h("thead", {}, h("tr", {}, ["Site", "Images", "Surveys", "Transects"].map((t, i) => h("th", { scope: "col", class: i ? "num" : "" }, t)),
          h("th", { scope: "col" }, h("span", { class: "sr-only" }, "Actions")))),
        h("tbody", {}, named.map((s) => h("tr", { "data-site": s.name },
          h("td", { class: "wide site-name" }, s.name), h("td", { class: "num", "data-label": "Images" }, String(s.images)),
          h("td", { class: "num", "data-label": "Surveys" }, String(s.surveys)),
          h("td", { class: "num", "data-label": "Transects" }, String(s.transects)),
          h("td", {}, editable ? h("button", { type: "button", class: "btn ghost small", "aria-label": `Rename site ${s.name}`,
            onclick: () => renameSite(project, s, known, say, refresh) }, "Rename") : null)))))));
  };
  return { card, draw };
}

function partLine(project, part, count, total, { editable, say, refresh }) {
  const list = h("ul", { class: "unplaced-list small", hidden: true });
  const words = { site: "no site", survey: "no survey" }[part];
  const show = h("button", { type: "button", class: "btn small", "aria-expanded": "false", "data-show": part }, "Show them");
  const set = editable ? h("button", { type: "button", class: "btn small primary", "data-set": part }, `Set their site, survey and transect`) : null;
  show.addEventListener("click", async () => {
    const open = list.hidden;
    list.hidden = !open;
    show.setAttribute("aria-expanded", String(open));
    show.textContent = open ? "Hide them" : "Show them";
    if (!open || list.childElementCount) return;
    let page;
    try {
      page = await api.get(`/projects/${project.id}/images`, { query: { without: part, limit: SHOWN } });
    } catch (err) {
      list.hidden = true;
      show.textContent = "Show them";
      show.setAttribute("aria-expanded", "false");
      say(`The images with ${words} did not load: ${err.message}. Press Show them again to retry.`, "bad");
      return;
    }
    list.append(...page.items.map((it) => h("li", {}, h("a", { href: `#/p/${project.id}/review/${it.id}` }, it.original_filename),
      it.site ? ` · ${it.site}` : "", it.survey ? ` · ${it.survey}` : "")));
    if (count > page.items.length) list.append(h("li", { class: "muted" }, `and ${count - page.items.length} more`));
  });
  set?.addEventListener("click", async () => {
    try {
      const items = await loadImages(project.id, { without: part });
      if (!(await editMetadata(project, items))) return;
      await refresh();
      say(`Saved the metadata of ${plural(items.length, "image")} that had ${words}. The lists are up to date.`, "ok");
    } catch (err) {
      say(`Not done: ${err.message}. Reload the page to see where things stand.`, "bad");
    }
  });
  const text = `${plural(count, "image")} of ${total} ${count === 1 ? "has" : "have"} ${words}`;
  return h("li", { "data-unplaced": part }, h("span", { id: `unplaced-${part}` }, text), " ", show, " ", set, list);
}

/** The card and draw(unplaced): the images with no site or survey (transects are optional). */
export function unplacedCard(project, options) {
  const body = h("div");
  const card = h("section", { class: "card", "aria-labelledby": "sec-unplaced", id: "unplaced-card" },
    h("h2", { id: "sec-unplaced" }, "Not placed yet"), body);
  const draw = (u) => {
    clear(body);
    if (!u.images) {
      body.append(h("div", { class: "empty" }, "No images yet. Upload a survey folder first; its sites and surveys then appear here."));
      return;
    }
    const parts = [["site", u.no_site], ["survey", u.no_survey]].filter(([, n]) => n > 0);
    body.append(parts.length
      ? h("p", { class: "small" }, "The cover report shows these images under “(no site)” or “(no survey)”, and trends leave them out. Set their site and survey to count them where they belong.")
      : h("p", { class: "small", id: "all-placed" }, `All ${plural(u.images, "image")} have a site and a survey.`));
    if (parts.length) body.append(h("ul", { class: "unplaced" }, parts.map(([part, n]) => partLine(project, part, n, u.images, options))));
    body.append(h("p", { class: "small muted", id: "unplaced-transect" }, u.no_transect === u.images
      ? "No image has a transect. That is fine where divers did not swim lines; where they did, set them so the intervals resample whole transects rather than single photos."
      : `${plural(u.no_transect, "image")} ${u.no_transect === 1 ? "has" : "have"} no transect (optional: only where divers swam lines).`));
  };
  return { card, draw };
}
