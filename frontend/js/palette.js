// Class colours and letters. Colour is never the only cue: every cell also shows its
// class letter. The default colours are the server's Okabe-Ito palette (uiconfig.js),
// distinguishable with the common colour-vision deficiencies.

/**
 * The colour of class `index` when it has none yet: the background grey for class 0,
 * then the palette's colours in turn. `palette` is the server's ({background, colours}).
 */
export function defaultColour(index, palette) {
  if (index === 0) return palette.background;
  return palette.colours[(index - 1) % palette.colours.length];
}

/** Short unique codes per class: first letter, or more letters when names share it. */
export function classCodes(names) {
  const codes = [];
  const used = new Set();
  for (const name of names) {
    const clean = String(name || "?").replace(/[^\p{L}\p{N}]/gu, "") || "?";
    let code = clean[0].toUpperCase();
    let n = 1;
    while (used.has(code) && n < clean.length) {
      n += 1;
      code = clean[0].toUpperCase() + clean.slice(1, n).toLowerCase();
    }
    let k = 2;
    const base = code;
    while (used.has(code)) code = `${base}${k++}`;
    used.add(code);
    codes.push(code);
  }
  return codes;
}

export function hexToRgb(hex) {
  const m = /^#?([0-9a-f]{6}|[0-9a-f]{3})$/i.exec(String(hex || "").trim());
  if (!m) return [128, 128, 128];
  let s = m[1];
  if (s.length === 3) s = s.split("").map((c) => c + c).join("");
  return [parseInt(s.slice(0, 2), 16), parseInt(s.slice(2, 4), 16), parseInt(s.slice(4, 6), 16)];
}

/** Black or white, whichever reads better on the colour. */
export function inkFor(hex) {
  const [r, g, b] = hexToRgb(hex).map((v) => {
    const c = v / 255;
    return c <= 0.03928 ? c / 12.92 : ((c + 0.055) / 1.055) ** 2.4;
  });
  const lum = 0.2126 * r + 0.7152 * g + 0.0722 * b;
  return lum > 0.35 ? "#111" : "#fff";
}

/** Sequential colour-blind-safe ramp (light sand to deep teal) for heat maps. */
export function heat(t) {
  const stops = [
    [0, [247, 245, 238]],
    [0.25, [199, 228, 222]],
    [0.5, [117, 188, 186]],
    [0.75, [39, 128, 140]],
    [1, [10, 60, 84]],
  ];
  const x = Math.max(0, Math.min(1, t));
  for (let i = 1; i < stops.length; i++) {
    if (x <= stops[i][0]) {
      const [t0, c0] = stops[i - 1];
      const [t1, c1] = stops[i];
      const f = (x - t0) / (t1 - t0);
      const c = c0.map((v, j) => Math.round(v + (c1[j] - v) * f));
      return `rgb(${c[0]}, ${c[1]}, ${c[2]})`;
    }
  }
  return "rgb(10, 60, 84)";
}
