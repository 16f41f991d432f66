// Photos no model can map (too small for the project's grid, or a stored file that does
// not open): how many, and, opened, which and why. The server says why (the image's
// unmappable_reason, the cover export's cannot_map); the gallery and the cover report
// show it with this note, and leave such photos out of their counts.

import { h } from "./ui.js";

// The photos a note lists by name; the rest are counted.
const LISTED = 50;

/** "2 photos cannot be mapped" ("" for none). */
export function unmappableText(count) {
  return count ? `${count} photo${count === 1 ? "" : "s"} cannot be mapped` : "";
}

/** The note over `items` ({id, name, reason}), each linking to its review screen; null for none. */
export function unmappableNote(items, pid, id) {
  if (!items.length) return null;
  const listed = items.slice(0, LISTED);
  return h("details", { class: "notice unmappable-note", id },
    h("summary", {}, `${unmappableText(items.length)}: see why`),
    h("p", { class: "small" }, "They stay in the project (you can tag, view or delete them), but no model can map them, so predictions, progress and cover leave them out."),
    h("ul", { class: "small" }, listed.map((it) => h("li", {}, h("a", { href: `#/p/${pid}/review/${it.id}` }, it.name), ` — ${it.reason}`))),
    items.length > listed.length ? h("p", { class: "small muted" }, `and ${items.length - listed.length} more`) : null);
}
