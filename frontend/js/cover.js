// Cover report: totals (seagrass cover, reviewed share, cells, uncertainty, model
// version), a map, percent cover per class per site and per image as stacked bars, all
// drawn from the same exports the user can download, and every export for download.

import { api, request, BASE } from "./api.js";
import { h, svg, clear } from "./ui.js";
import { inkFor } from "./palette.js";
import { servingOf } from "./data.js";
import { parseCsv } from "./csv.js";
import { drawCoverMap } from "./cover-map.js";
import { plural } from "./words.js";
import { unmappableNote } from "./unmappable.js";
import { renderSurveyCover } from "./cover-survey.js";
import { GROUPINGS, levelRows } from "./cover-by.js";

const PAGE = 60;

async function fetchCsv(pid, kind) {
  const res = await request("GET", `/projects/${pid}/exports/${kind}`, { raw: true, headers: { Accept: "text/csv" } });
  if (!res.ok) throw new Error(`could not load ${kind}: HTTP ${res.status}`);
  return parseCsv(await res.text());
}

// Every export of the project, with one line on what each is for.
export const EXPORT_KINDS = [
  ["cover-sites", "Cover per site (CSV)", "Mean percent cover per class for each site with its 95 % interval and sample size, raw and corrected for the model's errors."],
  ["cover-surveys", "Cover per survey (CSV)", "The same per survey and per site and survey, then the whole project: the table for trends."],
  ["cover-levels", "Cover at every level (CSV)", "Project, survey, site, site and survey, and transect rows in one table."],
  ["cover-images", "Cover per image (CSV)", "Percent cover per class for each image, with its tag, position, cell counts, uncertainty and model version."],
  ["cells", "Cells (CSV)", "One row per grid cell: its box, label, whether a person or the model gave it, and class probabilities."],
  ["image-labels", "Image tags (CSV)", "Each image's tag with its site, position, depth and time: the training labels."],
  ["coco", "COCO (JSON)", "Each cell as a polygon annotation of its class, for detection and segmentation tools."],
  ["coralnet", "CoralNet points (CSV)", "One point per cell centre with its label, for importing into CoralNet."],
  ["geojson", "GeoJSON", "Images with a position as points, percent cover as properties: opens in QGIS or any web map."],
];

export async function render(root, ctx) {
  const project = ctx.project;
  const classes = project.classList;
  const servingLine = h("p", { class: "small muted", id: "cover-serving" });
  const servingP = servingOf(project.id).catch(() => null);
  servingP.then((s) => { if (s) servingLine.textContent = `Predictions by ${s.label}`; });
  const exportHref = (kind) => `${BASE}/projects/${project.id}/exports/${kind}`;
  const dl = (kind, label) => h("a", { class: "btn", href: exportHref(kind), download: "" }, label);
  root.append(h("div", { class: "page-head" },
    h("div", { class: "grow" }, h("h1", {}, "Cover report"),
      h("p", {}, "Percent cover per class from reviewed cells where they exist, otherwise from the predictions of what serves the project.",
        project.unclassified_cells ? " Cells marked Unclassified (hidden by a fish or the frame) are left out of cover; each row gives their share." : ""),
      servingLine),
    h("div", { class: "row head-actions" },
      h("a", { class: "btn", href: `#/p/${project.id}/surveys`, id: "cover-structure" }, "Sites, surveys & cover settings"),
      dl("cover-sites", "Download per-site CSV"),
      dl("cover-images", "Download per-image CSV")),
  ));
  const legend = h("div", { class: "legend", "aria-label": "Classes" }, classes.map((c) =>
    h("span", { class: "chip" }, h("span", { class: "dot", style: { background: c.colour } }), `${c.code} · ${c.name}`)));
  const totals = h("dl", { class: "cover-totals", id: "cover-totals" });
  const siteBox = h("div", { class: "chart chart-scroll", id: "cover-by-box", "aria-live": "polite" });
  const byChoice = h("select", { id: "cover-by" }, GROUPINGS.map(([value, label]) => h("option", { value }, label)));
  const imageBox = h("div", { class: "chart chart-scroll" });
  const mapBox = h("div", { class: "map-box", id: "map-box" });
  const exportsList = h("ul", { class: "export-list", id: "export-list" }, EXPORT_KINDS.map(([kind, label, what]) =>
    h("li", {}, h("a", { class: "btn small", href: exportHref(kind), download: "", "data-export": kind }, label), h("span", { class: "small muted" }, what))));
  const surveyCard = h("section", { class: "card", "aria-labelledby": "c-survey", id: "survey-cover" },
    h("h2", { id: "c-survey" }, "Cover by site and survey, with intervals"));
  root.append(
    h("section", { class: "card", "aria-labelledby": "c-summary" }, h("h2", { id: "c-summary" }, "Summary"), totals),
    surveyCard,
    h("section", { class: "card", "aria-labelledby": "c-map" }, h("h2", { id: "c-map" }, "Map"), mapBox),
    h("section", { class: "card", "aria-labelledby": "c-sites" },
      h("div", { class: "row" }, h("h2", { id: "c-sites", style: { margin: 0 } }, "Cover per class"),
        h("label", { class: "row small", for: "cover-by", style: { gap: "6px" } }, "by", byChoice), h("span", { class: "spacer" }), legend),
      siteBox),
    h("section", { class: "card", "aria-labelledby": "c-images" }, h("h2", { id: "c-images" }, "By image"), imageBox),
    h("section", { class: "card", "aria-labelledby": "c-exports" }, h("h2", { id: "c-exports" }, "Exports"), exportsList),
  );
  const surveyDone = renderSurveyCover(surveyCard, project).catch((err) => {
    surveyCard.append(h("p", { class: "notice" }, `Survey cover not loaded: ${err.message}`));
  });
  const [sites, images, serving, caps] = await Promise.all([
    fetchCsv(project.id, "cover-sites"), fetchCsv(project.id, "cover-images"), servingP,
    api.get("/capabilities").catch(() => ({})),
  ]);
  drawTotals(totals, images, classes, serving, project.id);
  await surveyDone;
  const seagrass = (r) => seagrassCover(r, classes);
  const siteRows = sites.filter((r) => classes.some((c) => r[`cover_pct_${c.name}`] !== "")).map((r) => ({
    label: r.site || "(no site)",
    sub: [`${r.images_labelled}/${plural(r.images, "image")}`, Number(r.images_unmappable) > 0 ? `${r.images_unmappable} cannot be mapped` : "", r.source].filter(Boolean).join(" · "),
    after: unclassifiedNote(r),
    values: classes.map((c) => Number(r[`cover_pct_${c.name}`]) || 0),
  }));
  drawBars(siteBox, siteRows, classes, GROUPINGS[0][3]);
  let levels = null;
  byChoice.addEventListener("change", async () => {
    const [value, , level, empty] = GROUPINGS.find(([v]) => v === byChoice.value);
    if (value === "site") {
      drawBars(siteBox, siteRows, classes, empty);
      return;
    }
    try {
      levels ||= await api.get(`/projects/${project.id}/cover?levels=survey,site_survey,transect`);
      drawBars(siteBox, levelRows(levels, level, classes), classes, empty);
    } catch (err) {
      levels = null;
      clear(siteBox).append(h("p", { class: "notice" }, `Cover by ${value.replace("_", " and ")} not loaded: ${err.message}. Choose it again to retry.`));
    }
  });
  const imageRows = images.filter((r) => classes.some((c) => r[`cover_pct_${c.name}`] !== "")).map((r) => ({
    label: r.image,
    sub: [r.image_label ? `tag ${r.image_label}` : "untagged", r.site, r.source,
      r.cells_reviewed && r.cells_reviewed !== "0" ? `${r.cells_reviewed} reviewed` : "",
      r.uncertainty !== "" && r.uncertainty !== undefined ? `uncertainty ${Number(r.uncertainty).toFixed(2)}` : ""].filter(Boolean).join(" · "),
    after: unclassifiedNote(r),
    values: classes.map((c) => Number(r[`cover_pct_${c.name}`]) || 0),
    href: `#/p/${project.id}/review/${r.image_id}`,
  }));
  let shown = PAGE;
  const drawImages = () => {
    drawBars(imageBox, imageRows.slice(0, shown), classes, "No image has labelled or predicted cells yet.");
    if (imageRows.length > shown) {
      imageBox.append(h("div", { class: "row", style: { marginTop: "10px" } },
        h("span", { class: "muted small" }, `${shown} of ${plural(imageRows.length, "image")}`),
        h("button", { class: "btn small", type: "button", onclick: () => { shown += PAGE * 4; drawImages(); } }, "Show more")));
    }
  };
  drawImages();
  const points = images.filter((r) => r.latitude !== "" && r.longitude !== "").map((r) => ({
    kind: "image", lat: Number(r.latitude), lon: Number(r.longitude), cover: seagrass(r),
    label: r.image, href: `#/p/${project.id}/review/${r.image_id}`,
  }));
  if (!points.length) {
    // The GeoJSON holds only positioned images: say so before someone opens an empty map.
    exportsList.querySelector("[data-export=geojson]")?.parentElement.append(h("p", { class: "notice small", id: "geojson-empty" },
      "No image has a position yet, so the GeoJSON has no points. Add latitude and longitude (metadata CSV, camera GPS or the gallery's metadata editor), then download it again."));
  }
  drawCoverMap(mapBox, [...sitePoints(images, seagrass), ...points], {
    width: Math.max(340, Math.min(1100, mapBox.clientWidth || 900)),
    height: (mapBox.clientWidth || 900) < 600 ? 320 : 420,
    tileUrl: caps.map_tile_url || "",
  });
}

/** Seagrass cover of a cover row: every class but Background (index 0); null unlabelled. */
export function seagrassCover(row, classes) {
  if (!classes.some((c) => row[`cover_pct_${c.name}`] !== "")) return null;
  return classes.slice(1).reduce((s, c) => s + (Number(row[`cover_pct_${c.name}`]) || 0), 0);
}

/** One point per site: the mean position and mean seagrass cover of its images. */
function sitePoints(images, seagrass) {
  const bySite = new Map();
  for (const r of images) {
    if (!r.site || r.latitude === "" || r.longitude === "") continue;
    const s = bySite.get(r.site) || { lat: 0, lon: 0, n: 0, cover: 0, covered: 0 };
    s.lat += Number(r.latitude);
    s.lon += Number(r.longitude);
    s.n += 1;
    const c = seagrass(r);
    if (c != null) {
      s.cover += c;
      s.covered += 1;
    }
    bySite.set(r.site, s);
  }
  return [...bySite].map(([site, s]) => ({ kind: "site", label: site, lat: s.lat / s.n, lon: s.lon / s.n,
    cover: s.covered ? s.cover / s.covered : null }));
}

/**
 * The image counts of the summary, made once so its lines agree: `mapped` (the photos a
 * model can map; their cells make the totals), `withCover` (those of them with labelled
 * cells: the mean is over these) and `unmappable` (left out, each with why).
 */
export function coverCounts(images, classes) {
  const mapped = images.filter((r) => !r.cannot_map);
  return {
    mapped,
    withCover: mapped.filter((r) => seagrassCover(r, classes) != null),
    unmappable: images.filter((r) => r.cannot_map),
  };
}

/** What the total cover is a mean of, in words (`counts` from coverCounts). */
export function coverMeanText({ mapped, withCover }, background) {
  const n = withCover.length;
  const m = mapped.length;
  const images = (k) => `${k} image${k === 1 ? "" : "s"}`;
  if (n === 0) return m ? `none of the ${images(m)} has labelled cells yet` : "no photo can be mapped yet";
  const over = n === m ? `mean of ${images(n)}` : `mean of ${n} of ${images(m)} (${m - n} without labelled cells yet)`;
  return `${over}, all classes but ${background ?? "the background class"}`;
}

function drawTotals(box, images, classes, serving, pid) {
  const sum = (key) => images.reduce((s, r) => s + (Number(r[key]) || 0), 0);
  const counts = coverCounts(images, classes);
  const labelled = counts.withCover;
  const cover = labelled.length ? labelled.reduce((s, r) => s + seagrassCover(r, classes), 0) / labelled.length : null;
  const cellsTotal = sum("cells_total");
  const cellsReviewed = sum("cells_reviewed");
  const cellsLabelled = sum("cells_labelled");
  const unc = images.filter((r) => r.uncertainty !== "" && r.uncertainty !== undefined).map((r) => Number(r.uncertainty));
  const item = (id, term, value, note = "") => [h("dt", {}, term), h("dd", { id }, h("strong", {}, value), note ? h("span", { class: "small muted" }, ` ${note}`) : null)];
  const pct = (v) => `${v.toFixed(1)}%`;
  box.append(
    ...item("total-cover", "Total seagrass cover", cover == null ? "—" : pct(cover), coverMeanText(counts, classes[0]?.name)),
    ...item("reviewed-share", "Reviewed share", cellsTotal ? pct((100 * cellsReviewed) / cellsTotal) : "—", `${cellsReviewed} of ${plural(cellsTotal, "cell")} checked by a person`),
    ...item("cell-counts", "Cells", `${cellsLabelled} labelled`, `of ${cellsTotal} in ${plural(counts.mapped.length, "image")} (${cellsLabelled - cellsReviewed} from the model)`),
    ...item("mean-uncertainty", "Uncertainty", unc.length ? (unc.reduce((a, b) => a + b, 0) / unc.length).toFixed(2) : "—", unc.length ? `mean over ${unc.length} predicted images (0 certain, 1 guessing); per image below` : "no predictions yet"),
    ...item("cover-model", "Model version", serving?.label || "no model yet", serving?.since ? `serving since ${new Date(serving.since).toLocaleDateString()}` : ""),
  );
  const left = counts.unmappable.map((r) => ({ id: r.image_id, name: r.image, reason: r.cannot_map }));
  if (left.length) box.append(h("dt", {}, "Left out"), h("dd", { id: "cover-unmappable" }, unmappableNote(left, pid, "cover-unmappable-note")));
}

/** "5% unclassified" when cells were hidden (a fish, the frame): cover leaves them out. */
function unclassifiedNote(r) {
  const share = Number(r.unclassified_pct);
  return share > 0 ? `${share < 10 ? share.toFixed(1) : Math.round(share)}% unclassified` : "";
}

/** Horizontal stacked bars (0..100 %), with a table alternative for screen readers. */
export function drawBars(box, rows, classes, emptyText) {
  clear(box);
  if (!rows.length) {
    box.append(h("div", { class: "empty" }, emptyText));
    return;
  }
  // Narrow screens give the bars the room and cut the labels (full text in a tooltip).
  const boxW = box.clientWidth || 900;
  const labelW = boxW < 600 ? 120 : 300;
  // Room right of the bars for a note (the share of Unclassified cells) where a row has one.
  const afterW = rows.some((r) => r.after) ? (boxW < 600 ? 70 : 120) : 0;
  const barW = Math.max(160, Math.min(1000, boxW - labelW - 30 - afterW));
  const cut = (text, px) => {
    const n = Math.floor(px);
    return text.length > n ? `${text.slice(0, n - 1)}…` : text;
  };
  const rowH = 36;
  const top = 24;
  const width = labelW + barW + 20 + afterW;
  const height = top + rows.length * rowH + 8;
  // A chart whose rows are links is a group of them, not one image.
  const chart = svg("svg", { width, height, viewBox: `0 0 ${width} ${height}`, role: rows.some((r) => r.href) ? "group" : "img",
    "aria-label": `Stacked percent cover for ${plural(rows.length, "row")}` });
  for (const t of [0, 25, 50, 75, 100]) {
    const x = labelW + (barW * t) / 100;
    chart.append(svg("line", { x1: x, x2: x, y1: top - 6, y2: height - 6, stroke: "#e2ddd3" }),
      svg("text", { x, y: 14, "text-anchor": "middle", "font-size": 11, fill: "#5b676d" }, `${t}%`));
  }
  rows.forEach((r, i) => {
    const y = top + i * rowH;
    const name = cut(r.label, (labelW - 10) / 7.5);
    const labelEl = svg("text", { x: labelW - 10, y: y + 13, "text-anchor": "end", "font-size": 12.5, "font-weight": 600, fill: "#1d2a30" },
      svg("title", {}, r.label), name);
    chart.append(r.href ? svg("a", { href: r.href }, labelEl) : labelEl,
      svg("text", { x: labelW - 10, y: y + 27, "text-anchor": "end", "font-size": 10.5, fill: "#5b676d" },
        svg("title", {}, r.sub), cut(r.sub, (labelW - 10) / 5.8)));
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
  // In a hidden box: a table ignores the 1 px width and would widen the page.
  const table = h("div", { class: "sr-only" }, h("table", {},
    h("thead", {}, h("tr", {}, h("th", {}, "Row"), classes.map((c) => h("th", {}, `${c.name} %`)), afterW ? h("th", {}, "Unclassified") : null)),
    h("tbody", {}, rows.map((r) => h("tr", {}, h("td", {}, r.label), r.values.map((v) => h("td", {}, v.toFixed(1))), afterW ? h("td", {}, r.after || "") : null)))));
  box.append(chart, table);
}
