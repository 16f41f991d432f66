// A map of images and sites coloured by seagrass cover, drawn as SVG from their latitude
// and longitude (Web Mercator), with a scale bar and a north arrow: it needs no tile
// server. Where the installation names a tile URL (SEAGRASS_MAP_TILE_URL), its tiles are
// drawn underneath.

import { svg, h } from "./ui.js";
import { plural } from "./words.js";

const EARTH_M = 40075016.686; // equator length in metres
const LOW = [233, 225, 200]; // no seagrass: sand
const HIGH = [18, 94, 56]; // all seagrass: deep green

/** Colour of a seagrass cover (0..100 %) on the sand-to-green scale. */
export function coverColour(percent) {
  const t = Math.max(0, Math.min(1, percent / 100));
  const [r, g, b] = LOW.map((lo, i) => Math.round(lo + (HIGH[i] - lo) * t));
  return `rgb(${r}, ${g}, ${b})`;
}

// Web Mercator in [0, 1] world units.
const mx = (lon) => (lon + 180) / 360;
const my = (lat) => {
  const s = Math.sin((Math.max(-85, Math.min(85, lat)) * Math.PI) / 180);
  return 0.5 - Math.log((1 + s) / (1 - s)) / (4 * Math.PI);
};

function niceDistance(metres) {
  const p = 10 ** Math.floor(Math.log10(metres));
  const n = metres / p;
  return (n >= 5 ? 5 : n >= 2 ? 2 : 1) * p;
}

const fmtDistance = (m) => (m >= 1000 ? `${m / 1000} km` : `${m} m`);

/**
 * Draw `points` ({lat, lon, cover, label, href, kind: "image"|"site"}) into `box`.
 * Returns the SVG element, or an empty-state note when no point has a position.
 */
export function drawCoverMap(box, points, { width = 900, height = 420, tileUrl = "" } = {}) {
  const placed = points.filter((p) => Number.isFinite(p.lat) && Number.isFinite(p.lon));
  if (!placed.length) {
    const note = h("div", { class: "empty", id: "map-empty" }, "No image has a position yet: add latitude and longitude (metadata CSV, camera GPS or the gallery's metadata editor).");
    box.append(note);
    return null;
  }
  const xs = placed.map((p) => mx(p.lon));
  const ys = placed.map((p) => my(p.lat));
  const pad = 40;
  const midLat = placed.reduce((s, p) => s + p.lat, 0) / placed.length;
  // At least ~200 m across, so one site does not fill the world.
  const minSpan = 200 / (EARTH_M * Math.cos((midLat * Math.PI) / 180));
  let [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  const cx = (x0 + x1) / 2;
  const cy = (y0 + y1) / 2;
  const spanX = Math.max(x1 - x0, minSpan);
  const spanY = Math.max(y1 - y0, minSpan);
  // Room on the right for the site names.
  const scale = Math.min((width - 2 * pad - 90) / spanX, (height - 2 * pad) / spanY); // px per world unit
  [x0, y0] = [cx - (width / 2 - 45) / scale, cy - height / 2 / scale];
  [x1, y1] = [x0 + width / scale, y0 + height / scale];
  const px = (lon) => (mx(lon) - x0) * scale;
  const py = (lat) => (my(lat) - y0) * scale;

  // A group, not an image: the images' circles are links to their review.
  const map = svg("svg", { id: "cover-map", width: "100%", viewBox: `0 0 ${width} ${height}`, role: "group",
    "aria-label": `Map of ${plural(placed.length, "position")} coloured by seagrass cover`, class: "cover-map" });
  map.append(svg("rect", { x: 0, y: 0, width, height, fill: "#dbe9ef" }));
  if (tileUrl) drawTiles(map, tileUrl, { x0, y0, x1, y1, scale });
  // Graticule every "nice" step in degrees, for orientation without tiles.
  const degStep = niceDistance(((x1 - x0) * 360) / (width < 600 ? 2 : 4));
  for (let lon = Math.ceil((x0 * 360 - 180) / degStep) * degStep; lon < x1 * 360 - 180; lon += degStep) {
    const x = px(lon);
    map.append(svg("line", { x1: x, x2: x, y1: 0, y2: height, stroke: "#c3d6de", "stroke-width": 1 }),
      svg("text", { x: x + 3, y: height - 6, "font-size": 10, fill: "#445a63" }, `${lon.toFixed(4)}°`));
  }
  const sorted = [...placed].sort((a, b) => (a.kind === "site") - (b.kind === "site"));
  for (const p of sorted) {
    const site = p.kind === "site";
    const fill = p.cover == null ? "#ffffff" : coverColour(p.cover);
    const dot = svg("circle", { cx: px(p.lon), cy: py(p.lat), r: site ? 11 : 5, fill,
      stroke: site ? "#1d2a30" : "#445a63", "stroke-width": site ? 2 : 1, class: `map-${p.kind}`,
      "data-cover": p.cover == null ? "" : p.cover.toFixed(1) },
    svg("title", {}, `${p.label}: ${p.cover == null ? "no cover yet" : `${p.cover.toFixed(1)}% seagrass`}`));
    map.append(p.href ? svg("a", { href: p.href }, dot) : dot);
    if (site) {
      map.append(svg("text", { x: px(p.lon) + 15, y: py(p.lat) + 4, "font-size": 12.5, "font-weight": 700,
        fill: "#1d2a30", stroke: "#ffffff", "stroke-width": 3, "paint-order": "stroke", class: "map-site-label" }, p.label));
    }
  }
  // Scale bar: metres per pixel at the map's middle latitude.
  const metresPerPx = (EARTH_M * Math.cos((midLat * Math.PI) / 180)) / scale;
  const barM = niceDistance(metresPerPx * width * 0.2);
  const barPx = barM / metresPerPx;
  const sb = svg("g", { id: "map-scale", transform: `translate(16, ${height - 34})` },
    svg("rect", { x: -6, y: -16, width: barPx + 12, height: 30, fill: "#ffffffcc", rx: 3 }),
    svg("rect", { x: 0, y: 0, width: barPx, height: 6, fill: "#1d2a30" }),
    svg("rect", { x: barPx / 2, y: 0, width: barPx / 2, height: 6, fill: "#ffffff", stroke: "#1d2a30" }),
    svg("text", { x: 0, y: -4, "font-size": 11, fill: "#1d2a30" }, fmtDistance(barM)));
  // North arrow: Web Mercator keeps north straight up.
  const na = svg("g", { id: "map-north", transform: `translate(${width - 34}, 20)` },
    svg("path", { d: "M0 0 L10 28 L0 22 L-10 28 Z", fill: "#1d2a30" }),
    svg("text", { x: 0, y: 44, "text-anchor": "middle", "font-size": 13, "font-weight": 700, fill: "#1d2a30" }, "N"));
  map.append(sb, na);
  box.append(map, legend());
  return map;
}

function legend() {
  const stops = [0, 25, 50, 75, 100];
  return h("div", { class: "map-legend small", "aria-label": "Seagrass cover colours" },
    h("span", {}, "Seagrass cover:"),
    stops.map((s) => h("span", { class: "chip" }, h("span", { class: "dot", style: { background: coverColour(s) } }), `${s}%`)),
    h("span", { class: "muted" }, "Large circles: sites (mean of their images); small: images."));
}

/** Tiles of a {z}/{x}/{y} URL template under the drawing, at the zoom that fits. */
function drawTiles(map, template, { x0, y0, x1, y1, scale }) {
  const z = Math.max(0, Math.min(19, Math.round(Math.log2(scale / 256))));
  const n = 2 ** z;
  const size = scale / n;
  for (let tx = Math.floor(x0 * n); tx <= Math.floor(x1 * n); tx++) {
    for (let ty = Math.floor(y0 * n); ty <= Math.floor(y1 * n); ty++) {
      if (ty < 0 || ty >= n) continue;
      const href = template.replace("{z}", z).replace("{x}", ((tx % n) + n) % n).replace("{y}", ty);
      map.append(svg("image", { href, x: (tx / n - x0) * scale, y: (ty / n - y0) * scale, width: size, height: size, class: "map-tile" }));
    }
  }
}
