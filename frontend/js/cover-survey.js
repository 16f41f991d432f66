// Survey cover: each site's cover across its surveys with 95 % intervals (a trend chart
// per site, raw or corrected for the model's errors), the change between two surveys
// with its test, and a table of every site and survey with its sample size.

import { api } from "./api.js";
import { h, svg, clear } from "./ui.js";

// Marker shapes beside colour, so classes are told apart without colour too.
const SHAPES = ["circle", "square", "diamond", "triangle", "cross"];
const GROUP = "All seagrass";

/** "12.3 % (8.1–16.0)" or "12.3 % (no interval)"; "—" where there is no figure. */
export function figureText(f) {
  if (!f) return "—";
  // The cover class, where the project reports them, follows the mean.
  const mean = `${f.mean.toFixed(1)} %${f.cover_class ? ` [${f.cover_class} %]` : ""}`;
  return f.low == null ? `${mean} (no interval)` : `${mean} (${f.low.toFixed(1)}–${f.high.toFixed(1)})`;
}

function marker(shape, x, y, colour) {
  const r = 5;
  const common = { fill: colour, stroke: "#1d2a30", "stroke-width": 1 };
  if (shape === "square") return svg("rect", { x: x - r, y: y - r, width: 2 * r, height: 2 * r, ...common });
  if (shape === "diamond") return svg("path", { d: `M${x} ${y - r - 1}L${x + r + 1} ${y}L${x} ${y + r + 1}L${x - r - 1} ${y}Z`, ...common });
  if (shape === "triangle") return svg("path", { d: `M${x} ${y - r - 1}L${x + r + 1} ${y + r}L${x - r - 1} ${y + r}Z`, ...common });
  if (shape === "cross") return svg("path", { d: `M${x - r} ${y - r}L${x + r} ${y + r}M${x + r} ${y - r}L${x - r} ${y + r}`, stroke: colour, "stroke-width": 3 });
  return svg("circle", { cx: x, cy: y, r, ...common });
}

/** The series a site's trend draws: All seagrass, then each class but the first. */
function series(classes) {
  return [{ name: GROUP, colour: "#1d2a30", shape: "circle" },
    ...classes.slice(1).map((c, i) => ({ name: c.name, colour: c.colour, shape: SHAPES[(i + 1) % SHAPES.length] }))];
}

/** Cover per series across `rows` (one site's surveys, in order), with interval bars. */
export function drawTrend(box, rows, classes, which) {
  clear(box);
  if (!rows.length) {
    box.append(h("div", { class: "empty" }, "This site has no survey with cover yet."));
    return;
  }
  const lines = series(classes);
  const boxW = box.clientWidth || 900;
  const width = Math.max(320, Math.min(900, boxW));
  const height = width < 500 ? 260 : 320;
  // Room either side for the first and last survey's names, centred under their points.
  const left = 84, right = 44, top = 16, bottom = 48;
  const plotW = width - left - right, plotH = height - top - bottom;
  const x = (i) => left + (rows.length === 1 ? plotW / 2 : (plotW * i) / (rows.length - 1));
  const y = (v) => top + plotH * (1 - v / 100);
  const chart = svg("svg", { id: "trend-chart", width, height, viewBox: `0 0 ${width} ${height}`, role: "img",
    "aria-label": `${which} percent cover per survey with 95 % intervals` });
  for (const t of [0, 25, 50, 75, 100]) {
    chart.append(svg("line", { x1: left, x2: width - right, y1: y(t), y2: y(t), stroke: "#e2ddd3" }),
      svg("text", { x: left - 8, y: y(t) + 4, "text-anchor": "end", "font-size": 11, fill: "#4a565c" }, `${t}%`));
  }
  rows.forEach((r, i) => {
    const label = r.survey ?? "(no survey)";
    chart.append(svg("text", { x: x(i), y: height - bottom + 18, "text-anchor": "middle", "font-size": 11, fill: "#1d2a30" },
      label.length > 14 ? `${label.slice(0, 13)}…` : label),
    svg("text", { x: x(i), y: height - bottom + 32, "text-anchor": "middle", "font-size": 10, fill: "#4a565c" }, `n = ${r.images}`));
  });
  lines.forEach((s, k) => {
    const shift = (k - (lines.length - 1) / 2) * 4; // a small offset keeps bars apart
    const points = rows.map((r, i) => ({ i, f: (which === "corrected" ? r.corrected : r.raw)?.[s.name] }));
    const path = points.filter((p) => p.f).map((p, n) => `${n ? "L" : "M"}${x(p.i) + shift} ${y(p.f.mean)}`).join("");
    if (path) chart.append(svg("path", { d: path, fill: "none", stroke: s.colour, "stroke-width": 2, "stroke-dasharray": k === 0 ? "" : "5 3" }));
    for (const p of points) {
      if (!p.f) continue;
      const cx = x(p.i) + shift;
      if (p.f.low != null) chart.append(svg("line", { x1: cx, x2: cx, y1: y(p.f.low), y2: y(p.f.high), stroke: s.colour, "stroke-width": 1.5 }));
      const dot = marker(s.shape, cx, y(p.f.mean), s.colour);
      dot.append(svg("title", {}, `${s.name}, ${rows[p.i].survey ?? "no survey"}: ${figureText(p.f)}`));
      chart.append(dot);
    }
  });
  const legend = h("div", { class: "legend", "aria-hidden": "true" }, lines.map((s) => {
    const key = svg("svg", { width: 14, height: 14, viewBox: "0 0 14 14" }, marker(s.shape, 7, 7, s.colour));
    return h("span", { class: "chip" }, key, s.name);
  }));
  const table = h("div", { class: "sr-only" }, h("table", {},
    h("caption", {}, `${which} cover per survey, percent, with 95 % interval`),
    h("thead", {}, h("tr", {}, h("th", {}, "Survey"), h("th", {}, "Images"), lines.map((s) => h("th", {}, s.name)))),
    h("tbody", {}, rows.map((r) => h("tr", {}, h("td", {}, r.survey ?? "(no survey)"), h("td", {}, String(r.images)),
      lines.map((s) => h("td", {}, figureText((which === "corrected" ? r.corrected : r.raw)?.[s.name]))))))));
  box.append(chart, legend, table);
}

function surveyTable(levels) {
  const rows = levels.filter((l) => l.level === "site_survey");
  if (!rows.length) return h("div", { class: "empty" }, "No image has a site and labelled cells yet.");
  // Scrolls sideways on a phone: focusable, so a keyboard can scroll it too.
  return h("div", { class: "chart-scroll", tabindex: 0, role: "region", "aria-label": "Cover by site and survey (scrolls sideways)" },
    h("table", { class: "data", id: "survey-table" },
    h("thead", {}, h("tr", {}, ["Site", "Survey", "Images", `${GROUP}, raw`, `${GROUP}, corrected`].map((t) => h("th", { scope: "col" }, t)))),
    h("tbody", {}, rows.map((l) => h("tr", {},
      h("td", {}, l.site ?? "(no site)"), h("td", {}, l.survey ?? "(no survey)"),
      h("td", {}, l.unit === "transect" ? `${l.images} (${l.units} transects)` : String(l.images)),
      h("td", {}, figureText(l.raw[GROUP])),
      h("td", {}, !l.corrected ? "no correction" : l.corrected[GROUP] ? figureText(l.corrected[GROUP]) : "not corrected: a class has no reviewed cell"))))));
}

/** The survey cover card: correction note, trend per site, difference test, table. */
export async function renderSurveyCover(card, project) {
  const report = await api.get(`/projects/${project.id}/cover?levels=project,site_survey`);
  const pairs = report.levels.filter((l) => l.level === "site_survey" && l.site != null);
  const sites = [...new Set(pairs.map((l) => l.site))];
  const note = h("p", { class: "small", id: "cover-correction" }, report.correction.note);
  const siteSel = h("select", { id: "trend-site" }, sites.map((s) => h("option", { value: s }, s)));
  const whichSel = h("select", { id: "trend-which" }, h("option", { value: "raw" }, "Raw (as labelled)"),
    h("option", { value: "corrected", disabled: report.correction.cells === 0 }, "Corrected for the model's errors"));
  const chartBox = h("div", { class: "chart", id: "trend-box" });
  const firstSel = h("select", { id: "diff-first" });
  const secondSel = h("select", { id: "diff-second" });
  const result = h("p", { id: "trend-difference", "aria-live": "polite", class: "small" });
  const draw = () => {
    const rows = pairs.filter((l) => l.site === siteSel.value);
    drawTrend(chartBox, rows, project.classList, whichSel.value);
    const named = rows.filter((r) => r.survey != null);
    for (const [sel, pick] of [[firstSel, 0], [secondSel, named.length - 1]]) {
      clear(sel);
      named.forEach((r, i) => {
        sel.append(h("option", { value: r.survey, selected: i === pick }, r.survey));
      });
    }
    result.textContent = "";
  };
  const compare = async () => {
    try {
      const d = await api.get(`/projects/${project.id}/cover/difference?${new URLSearchParams({ site: siteSel.value, first: firstSel.value, second: secondSel.value })}`);
      const wanted = whichSel.value === "corrected";
      const fixed = wanted && d.corrected ? d.corrected[GROUP] : null;
      const c = fixed || d.raw[GROUP];
      const why = wanted && !fixed ? " (raw cover: not every class in it has reviewed cells, so it has no corrected figure)" : "";
      const sign = c && c.change >= 0 ? "+" : "";
      result.textContent = !c ? `No figure to compare for ${GROUP.toLowerCase()}.` : c.low == null
        ? `${GROUP}${why}: ${sign}${c.change.toFixed(1)} percentage points; ${d.note}`
        : `${GROUP}${why}: ${sign}${c.change.toFixed(1)} percentage points (95 % interval ${c.low.toFixed(1)} to ${c.high.toFixed(1)}, p = ${c.p_value.toFixed(3)}): ${c.low > 0 || c.high < 0 ? "a change the data support" : "no clear change"}.`;
    } catch (err) {
      result.textContent = `Not compared: ${err.message}`;
    }
  };
  siteSel.addEventListener("change", draw);
  whichSel.addEventListener("change", draw);
  const field = (id, label, el) => h("div", { class: "field" }, h("label", { for: id }, label), el);
  // Element.append writes a null as the text "null": leave out the parts a project without sites lacks.
  card.append(...[note,
    sites.length ? h("div", { class: "row wrap" }, field("trend-site", "Site", siteSel), field("trend-which", "Cover", whichSel)) : null,
    chartBox,
    sites.length ? h("div", { class: "row wrap" }, field("diff-first", "From survey", firstSel), field("diff-second", "To survey", secondSel),
      h("button", { class: "btn", type: "button", id: "diff-run", onclick: compare }, "Compare")) : null,
    result,
    h("h3", {}, "Every site and survey"),
    h("p", { class: "small muted" }, `Mean percent cover with its 95 % interval; ${report.interval}.`),
    report.cover_scale ? h("p", { class: "small", id: "cover-scale-used" }, `Cover classes, in brackets after each mean, are on ${report.cover_scale}.`) : null,
    surveyTable(report.levels)].filter(Boolean));
  if (sites.length) draw();
  else chartBox.append(h("div", { class: "empty" }, "No image has a site and a survey with labelled cells yet. Set sites and surveys on Sites & surveys, in the gallery's metadata editor or in a metadata CSV."));
}
