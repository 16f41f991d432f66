// The cover report's grouping beside "by site": percent cover per class per survey (in
// date order), per site and survey, or per transect, as rows for the stacked bars, from
// the same cover figures the survey table and the level CSVs give.

import { plural } from "./words.js";

// Each grouping: its label in the control, the report level it reads, and what an empty
// chart says to do.
export const GROUPINGS = [
  ["site", "Site", "site", "No site has labelled or predicted cells yet. Tag, review or predict first."],
  ["survey", "Survey (by date)", "survey", "No survey has images with labelled cells yet. Give images a survey on Sites & surveys or in the gallery's metadata editor."],
  ["site_survey", "Site and survey", "site_survey", "No image has both a site and a survey with labelled cells yet."],
  ["transect", "Transect", "transect", "No image has a transect with labelled cells yet. Set transects in the gallery's metadata editor or a metadata CSV (only where divers swam lines)."],
];

/** "March visit (2026-03-14)"; a survey named by its date is that date alone. */
export function surveyLabel(l) {
  if (l.survey == null) return "(no survey)";
  return l.survey_date && l.survey_date !== l.survey ? `${l.survey} (${l.survey_date})` : l.survey;
}

function label(l) {
  const site = l.site ?? "(no site)";
  if (l.level === "survey") return surveyLabel(l);
  if (l.level === "site_survey") return `${site} · ${surveyLabel(l)}`;
  return `${site} · ${surveyLabel(l)} · ${l.transect ?? "(no transect)"}`;
}

/** Stacked-bar rows of `report` at `level`: raw mean cover per class, with sample sizes. */
export function levelRows(report, level, classes) {
  return report.levels
    .filter((l) => l.level === level && classes.some((c) => l.raw[c.name]))
    .map((l) => ({
      label: label(l),
      sub: [`${plural(l.images, "image")}`, l.unit === "transect" ? `${l.units} transects` : "",
        l.cells_reviewed ? `${l.cells_reviewed} of ${l.cells} cells reviewed` : "model only"].filter(Boolean).join(" · "),
      after: "",
      values: classes.map((c) => l.raw[c.name]?.mean ?? 0),
    }));
}
