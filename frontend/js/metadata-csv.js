// The metadata CSV checked in the browser before anything is sent: which columns it has
// and which rows match the chosen files by name, as the server will match them.

import { parseCsv } from "./csv.js";
import { plural } from "./words.js";

async function readHead(file, bytes = 64 * 1024) {
  return file.slice(0, bytes).text();
}

function columnsOf(text) {
  const first = text.replace(/^\uFEFF/, "").split(/\r?\n/, 1)[0] || "";
  return first.split(",").map((c) => c.trim().replace(/^"|"$/g, "").toLowerCase());
}

/** Whether a CSV has a `filename` column (a survey folder's other tables do not). */
export async function isMetadataCsv(file) {
  return columnsOf(await readHead(file)).includes("filename");
}

/**
 * {ok, message, columns, rows, matched}: the columns found and how many rows name one of
 * `fileNames`. `known` lists the columns the server reads (ui-config's metadata_columns).
 * Rows for images already in the project are matched by the server too, so unmatched
 * rows are reported, not refused.
 */
export async function checkMetadataCsv(file, fileNames, known) {
  let text;
  try {
    text = (await file.text()).replace(/^\uFEFF/, "");
  } catch (err) {
    return { ok: false, message: `Could not read ${file.name}: ${err.message}` };
  }
  const columns = columnsOf(text);
  if (!columns.includes("filename")) {
    return { ok: false, columns, message: `${file.name} has no "filename" column (found: ${columns.join(", ") || "none"}); it will not match any image.` };
  }
  const found = columns.filter((c) => known.includes(c) && c !== "filename");
  const unknown = columns.filter((c) => c && !known.includes(c));
  const rows = parseCsv(text).map((r) => Object.fromEntries(Object.entries(r).map(([k, v]) => [k.trim().toLowerCase(), v.trim()])));
  const names = new Set(fileNames);
  const matched = rows.filter((r) => names.has(r.filename)).length;
  const parts = [`Columns found: ${found.join(", ") || "none besides filename"}.`];
  if (unknown.length) parts.push(`Ignored: ${unknown.join(", ")}.`);
  parts.push(fileNames.length
    ? `${matched} of ${plural(rows.length, "row")} match the ${plural(fileNames.length, "chosen file")}.`
    : `${plural(rows.length, "row")}; choose the photos to see which match.`);
  return { ok: true, columns, rows: rows.length, matched, message: parts.join(" ") };
}
