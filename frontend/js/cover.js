// Cover report: percent cover per class per site and per image as stacked bars, drawn
// from the same CSV exports the user can download.

import { request, BASE } from "./api.js";
import { h, svg, clear } from "./ui.js";
import { inkFor } from "./palette.js";
import { servingOf } from "./data.js";

const PAGE = 60;

export function parseCsv(text) {
  const rows = [];
  let row = [];
  let field = "";
  let quoted = false;
  for (let i = 0; i < text.length; i++) {
    const ch = text[i];
    if (quoted) {
      if (ch === '"') {
        if (text[i + 1] === '"') {
          field += '"';
          i++;
        } else quoted = false;
      } else field += ch;
    } else if (ch === '"') quoted = true;
    else if (ch === ",") {
      row.push(field);
      field = "";
    } else if (ch === "\n" || ch === "\r") {
      if (ch === "\r" && text[i + 1] === "\n") i++;
      row.push(field);
      rows.push(row);
      row = [];
      field = "";
    } else field += ch;
  }
  if (field || row.length) {
    row.push(field);
    rows.push(row);
  }
  const [head = [], ...body] = rows;
  return body.filter((r) => r.length > 1 || r[0]).map((r) => Object.fromEntries(head.map((k, i) => [k, r[i] ?? ""])));
}

async function fetchCsv(pid, kind) {
  const res = await request("GET", `/projects/${pid}/exports/${kind}`, { raw: true, headers: { Accept: "text/csv" } });
  if (!res.ok) throw new Error(`could not load ${kind}: HTTP ${res.status}`);
  return parseCsv(await res.text());
}

export async function render(root, ctx) {
  const project = ctx.project;
  const classes = project.classList;
  const servingLine = h("p", { class: "small muted", id: "cover-serving" });
  servingOf(project.id).then((s) => { servingLine.textContent = `Predictions by ${s.label}`; }).catch(() => {});
  const dl = (kind, label) => h("a", { class: "btn", href: `${BASE}/projects/${project.id}/exports/${kind}`, download: "" }, label);
  root.append(h("div", { class: "page-head" },
    h("div", { class: "grow" }, h("h1", {}, "Cover report"),
      h("p", {}, "Percent cover per class from reviewed cells where they exist, otherwise from the predictions of what serves the project.",
        project.unclassified_cells ? " Cells marked Unclassified (hidden by a fish or the frame) are left out of cover; each row gives their share." : ""),
      servingLine),
    dl("cover-sites", "Download per-site CSV"),
    dl("cover-images", "Download per-image CSV"),
  ));
  const legend = h("div", { class: "legend", "aria-label": "Classes" }, classes.map((c) =>
    h("span", { class: "chip" }, h("span", { class: "dot", style: { background: c.colour } }), `${c.code} · ${c.name}`)));
  const siteBox = h("div", { class: "chart chart-scroll" });
  const imageBox = h("div", { class: "chart chart-scroll" });
  root.append(
    h("section", { class: "card", "aria-labelledby": "c-sites" },
      h("div", { class: "row" }, h("h2", { id: "c-sites", style: { margin: 0 } }, "By site"), h("span", { class: "spacer" }), legend),
      siteBox),
    h("section", { class: "card", "aria-labelledby": "c-images" }, h("h2", { id: "c-images" }, "By image"), imageBox),
  );
  const [sites, images] = await Promise.all([fetchCsv(project.id, "cover-sites"), fetchCsv(project.id, "cover-images")]);
  const siteRows = sites.filter((r) => classes.some((c) => r[`cover_${c.name}`] !== "")).map((r) => ({
    label: r.site || "(no site)",
    sub: `${r.images_labelled}/${r.images} images · ${r.source}`,
    after: unclassifiedNote(r),
    values: classes.map((c) => Number(r[`cover_${c.name}`]) || 0),
  }));
  drawBars(siteBox, siteRows, classes, "No site has labelled or predicted cells yet. Tag, review or predict first.");
  const imageRows = images.filter((r) => classes.some((c) => r[`cover_${c.name}`] !== "")).map((r) => ({
    label: r.image,
    sub: `${r.site ? `${r.site} · ` : ""}${r.source}${r.cells_reviewed && r.cells_reviewed !== "0" ? ` · ${r.cells_reviewed} reviewed` : ""}`,
    after: unclassifiedNote(r),
    values: classes.map((c) => Number(r[`cover_${c.name}`]) || 0),
    href: `#/p/${project.id}/review/${r.image_id}`,
  }));
  let shown = PAGE;
  const drawImages = () => {
    drawBars(imageBox, imageRows.slice(0, shown), classes, "No image has labelled or predicted cells yet.");
    if (imageRows.length > shown) {
      imageBox.append(h("div", { class: "row", style: { marginTop: "10px" } },
        h("span", { class: "muted small" }, `${shown} of ${imageRows.length} images`),
        h("button", { class: "btn small", type: "button", onclick: () => { shown += PAGE * 4; drawImages(); } }, "Show more")));
    }
  };
  drawImages();
}

/** "5% unclassified" when cells were hidden (a fish, the frame): cover leaves them out. */
function unclassifiedNote(r) {
  const share = Number(r.unclassified_share);
  return share > 0 ? `${share < 10 ? share.toFixed(1) : Math.round(share)}% unclassified` : "";
}

/** Horizontal stacked bars (0..100 %), with a table alternative for screen readers. */
export function drawBars(box, rows, classes, emptyText) {
  clear(box);
  if (!rows.length) {
    box.append(h("div", { class: "empty" }, emptyText));
    return;
  }
  const labelW = 230;
  // Room right of the bars for a note (the share of Unclassified cells) where a row has one.
  const afterW = rows.some((r) => r.after) ? 120 : 0;
  const barW = Math.max(320, Math.min(1000, (box.clientWidth || 900) - labelW - 30 - afterW));
  const rowH = 36;
  const top = 24;
  const width = labelW + barW + 20 + afterW;
  const height = top + rows.length * rowH + 8;
  const chart = svg("svg", { width, height, viewBox: `0 0 ${width} ${height}`, role: "img",
    "aria-label": `Stacked percent cover for ${rows.length} rows` });
  for (const t of [0, 25, 50, 75, 100]) {
    const x = labelW + (barW * t) / 100;
    chart.append(svg("line", { x1: x, x2: x, y1: top - 6, y2: height - 6, stroke: "#e2ddd3" }),
      svg("text", { x, y: 14, "text-anchor": "middle", "font-size": 11, fill: "#6e7a80" }, `${t}%`));
  }
  rows.forEach((r, i) => {
    const y = top + i * rowH;
    const name = r.label.length > 30 ? `${r.label.slice(0, 29)}…` : r.label;
    const labelEl = svg("text", { x: labelW - 10, y: y + 13, "text-anchor": "end", "font-size": 12.5, "font-weight": 600, fill: "#1d2a30" }, name);
    chart.append(r.href ? svg("a", { href: r.href }, labelEl) : labelEl,
      svg("text", { x: labelW - 10, y: y + 27, "text-anchor": "end", "font-size": 10.5, fill: "#6e7a80" }, r.sub));
    if (r.after) {
      chart.append(svg("text", { x: labelW + barW + 10, y: y + rowH / 2 - 1, "font-size": 11, fill: "#4a565c", class: "bar-after" }, r.after));
    }
    let x = labelW;
    r.values.forEach((v, c) => {
      const w = (barW * v) / 100;
      if (w <= 0) return;
      const rect = svg("rect", { x, y: y + 3, width: Math.max(0, w - 1), height: rowH - 12, fill: classes[c].colour, rx: 2 },
        svg("title", {}, `${r.label}: ${classes[c].name} ${v.toFixed(1)}%`));
      chart.append(rect);
      if (w > 26) {
        chart.append(svg("text", { x: x + w / 2, y: y + rowH / 2 - 1, "text-anchor": "middle", "font-size": 11, "font-weight": 700,
          fill: inkFor(classes[c].colour), "pointer-events": "none" }, `${classes[c].code} ${Math.round(v)}`));
      }
      x += w;
    });
  });
  const table = h("table", { class: "sr-only" },
    h("thead", {}, h("tr", {}, h("th", {}, "Row"), classes.map((c) => h("th", {}, `${c.name} %`)), afterW ? h("th", {}, "Unclassified") : null)),
    h("tbody", {}, rows.map((r) => h("tr", {}, h("td", {}, r.label), r.values.map((v) => h("td", {}, v.toFixed(1))), afterW ? h("td", {}, r.after || "") : null))));
  box.append(chart, table);
}
