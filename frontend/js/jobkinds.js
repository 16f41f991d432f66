// The job-kind registry as the server serves it (GET /job-kinds), read once per page
// load: each kind's name for people, its parameters' schema, and the card the Jobs
// screen offers it with. Screens name and offer kinds only through it.

import { api } from "./api.js";

let read = null;

/** The kinds in the registry's order, and by name: { list, byName }. */
export function jobKinds() {
  read ||= api.get("/job-kinds")
    .then((list) => ({ list, byName: Object.fromEntries(list.map((k) => [k.name, k])) }))
    .catch((err) => { read = null; throw err; });
  return read;
}

/** A kind's name for people; its registry name where the registry is unavailable. */
export function jobTitle(kinds, name) {
  return kinds?.byName[name]?.title || name;
}
