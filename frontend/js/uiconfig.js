// The defaults and limits the server defines (GET /ui-config), read once per page load:
// a new project's classes, colours and prompts, the largest grid, the metadata CSV's
// columns. Screens take these tables from here and write none of them themselves.

import { api } from "./api.js";

let read = null;

/** {default_classes, default_prompts, palette: {background, colours}, grid: {default_rows, default_cols, max}, metadata_columns} */
export function uiConfig() {
  read ||= api.get("/ui-config").catch((err) => { read = null; throw err; });
  return read;
}
