// A project's cover-class scale: its classes' percent edges, read from what an admin
// types ("0, 10, 30, 70, 100") and checked by the rules the server keeps; the limits
// (first and last edge, fewest and most classes) and the well-known scales come from
// ui-config's `cover`, so this file holds no copy of them.

const NUMBER = /^\d+(\.\d+)?$/;

/** The classes' names from their edges, as the server names them ("0-5", "5-25", ...). */
export function classNames(bounds) {
  return bounds.slice(1).map((high, i) => `${bounds[i]}-${high}`);
}

/** {bounds} for edges typed as "0, 10, 30, 70, 100", or {problem} in plain words. */
export function parseEdges(text, limits) {
  const tokens = String(text).trim().split(/[\s,;]+/).filter(Boolean).map((t) => t.replace(/%$/, ""));
  const low = limits.lowest_edge;
  const high = limits.highest_edge;
  if (!tokens.length) return { problem: `Type the class edges in percent, such as “${limits.example}”.` };
  const bad = tokens.findIndex((t) => !NUMBER.test(t));
  if (bad >= 0) return { problem: `“${tokens[bad]}” (edge ${bad + 1}) is not a number of percent; type the edges as “${limits.example}”.` };
  const bounds = tokens.map(Number);
  const bins = bounds.length - 1;
  if (bins < limits.min_bins || bins > limits.max_bins) {
    return { problem: `${bounds.length} edges make ${bins} class${bins === 1 ? "" : "es"}; a scale has ${limits.min_bins} to ${limits.max_bins} classes (${limits.min_bins + 1} to ${limits.max_bins + 1} edges).` };
  }
  if (bounds[0] !== low) return { problem: `The first edge must be ${low} %, not ${bounds[0]}.` };
  if (bounds[bins] !== high) return { problem: `The last edge must be ${high} %, not ${bounds[bins]}.` };
  for (let i = 1; i < bounds.length; i += 1) {
    if (bounds[i] === bounds[i - 1]) return { problem: `The edge ${bounds[i]} comes twice; each edge once, increasing.` };
    if (bounds[i] < bounds[i - 1]) return { problem: `The edges must increase: ${bounds[i]} comes after ${bounds[i - 1]}.` };
  }
  return { bounds };
}

/** The well-known scale `bounds` are (null: the default), or null for a scale of its own. */
export function scaleOf(bounds, limits) {
  const edges = bounds || limits.scales.find((s) => s.key === "default").bounds;
  return limits.scales.find((s) => s.bounds.length === edges.length && s.bounds.every((b, i) => b === edges[i])) || null;
}

/** The scale in words: "the Domin scale (0-1, 1-4, ... %)" or "your own scale (...)". */
export function scaleText(bounds, limits) {
  const scale = scaleOf(bounds, limits);
  const edges = bounds || scale.bounds;
  const classes = `${classNames(edges).join(", ")} %`;
  if (!scale) return `the project's own scale (${classes})`;
  return `the ${scale.name} scale (${classes})${scale.key === "default" ? ", the default" : ""}`;
}
