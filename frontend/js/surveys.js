// Sites and surveys screen: the project's survey structure (sites, surveys with their
// dates, the images not placed yet) and its cover settings, each card saying what its
// last action did.

import { api } from "./api.js";
import { h } from "./ui.js";
import { uiConfig } from "./uiconfig.js";
import { surveysCard } from "./survey-list.js";
import { sitesCard, unplacedCard } from "./site-list.js";
import { coverSettingsCard } from "./cover-settings.js";

/** A status line for one card: say(text, kind) with kind "ok", "bad" or "". */
function statusLine(id) {
  const el = h("p", { class: "status-line small", id, role: "status", "aria-live": "polite" });
  const say = (text, kind = "") => {
    el.textContent = text;
    el.className = `status-line small ${kind}`;
  };
  return { el, say };
}

export async function render(root, ctx) {
  const project = ctx.project;
  const editable = project.role === "admin" || project.role === "annotator";
  const config = await uiConfig();
  if (!ctx.isCurrent()) return;
  root.append(h("div", { class: "page-head" },
    h("div", { class: "grow" }, h("h1", {}, "Sites and surveys"),
      h("p", {}, "Where and when each photo was taken. The cover report groups cover by site, by survey and by transect from what is set here."),
      editable ? null : h("p", { class: "notice small", id: "surveys-readonly" }, "You can look but not change: annotators and admins of this project edit sites and surveys.")),
    h("div", { class: "row head-actions" }, h("a", { class: "btn", href: `#/p/${project.id}/cover` }, "Open the cover report"))));
  const lines = { surveys: statusLine("surveys-status"), sites: statusLine("sites-status"),
    unplaced: statusLine("unplaced-status"), cover: statusLine("cover-settings-status") };
  let cards = null;
  const refresh = async () => {
    const [sites, surveys, unplaced] = await Promise.all([
      api.get(`/projects/${project.id}/sites`),
      api.get(`/projects/${project.id}/surveys`),
      api.get(`/projects/${project.id}/surveys/unplaced`),
    ]);
    cards.surveys.draw(surveys);
    cards.sites.draw(sites);
    cards.unplaced.draw(unplaced);
  };
  cards = {
    unplaced: unplacedCard(project, { editable, say: lines.unplaced.say, refresh }),
    surveys: surveysCard(project, { editable, say: lines.surveys.say, refresh }),
    sites: sitesCard(project, { editable, say: lines.sites.say, refresh }),
  };
  cards.unplaced.card.append(lines.unplaced.el);
  cards.surveys.card.append(lines.surveys.el);
  cards.sites.card.append(lines.sites.el);
  const settings = coverSettingsCard(project, config.cover, { editable: project.role === "admin", say: lines.cover.say });
  settings.append(lines.cover.el);
  root.append(cards.unplaced.card, h("div", { class: "grid-2 survey-cards" }, cards.surveys.card, cards.sites.card), settings);
  await refresh();
}
