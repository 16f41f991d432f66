import { test } from "node:test";
import assert from "node:assert/strict";
import { surveyChanges, changesText } from "../../../frontend/js/survey-list.js";
import { groupProblem, settingsChangeText } from "../../../frontend/js/cover-settings.js";
import { levelRows, surveyLabel } from "../../../frontend/js/cover-by.js";

const LIMITS = { max_groups: 2, max_group_name: 12, all_seagrass: "All seagrass" };
const CLASSES = ["Background", "Ferny", "Strappy"];

test("only changed surveys are sent, with only what changed", () => {
  const surveys = [{ id: 1, name: "V1", date: null }, { id: 2, name: "V2", date: "2026-03-14" }, { id: 3, name: "V3", date: null }];
  const edited = new Map([[1, { name: " V1 ", date: "2026-01-02" }], [2, { name: "Spring", date: "" }], [3, { name: "V3", date: "" }]]);
  const changes = surveyChanges(surveys, edited);
  assert.deepEqual(changes, [{ id: 1, date: "2026-01-02" }, { id: 2, name: "Spring", date: null }]);
  assert.equal(changesText(surveys, changes), "“V1” is dated 2026-01-02; “V2” is now “Spring” and has no date now");
});

test("group problems are said in plain words, first one first", () => {
  const ok = [{ name: "Seagrass B", members: ["Ferny"] }];
  assert.equal(groupProblem(ok, CLASSES, LIMITS), "");
  assert.match(groupProblem([{ name: " ", members: [] }], CLASSES, LIMITS), /Group 1 needs a name/);
  assert.match(groupProblem([{ name: "Ferny", members: ["Ferny"] }], CLASSES, LIMITS), /a class's name/);
  assert.match(groupProblem([{ name: "All seagrass", members: ["Ferny"] }], CLASSES, LIMITS), /the group every report gives/);
  assert.match(groupProblem([...ok, ...ok], CLASSES, LIMITS), /Two groups are called “Seagrass B”/);
  assert.match(groupProblem([{ name: "Empty", members: [] }], CLASSES, LIMITS), /has no classes/);
  assert.match(groupProblem([{ name: "x".repeat(13), members: ["Ferny"] }], CLASSES, LIMITS), /longer than 12/);
  assert.match(groupProblem([...ok, ...ok, ...ok], CLASSES, LIMITS), /at most 2 groups; remove 1/);
});

test("a settings save says what it changes", () => {
  const before = { cover_classes: false, class_groups: { Old: ["Ferny"], Kept: ["Ferny"] } };
  const after = { cover_classes: true, class_groups: { Kept: ["Ferny", "Strappy"], New: ["Strappy"] } };
  assert.equal(settingsChangeText(before, after),
    "the report now gives each figure's cover class; “Kept” now sums Ferny + Strappy; adds the group “New” (Strappy); drops the group “Old”");
  assert.equal(settingsChangeText(before, before), "");
});

test("cover rows per survey and transect name their level and sample size", () => {
  const fig = (mean) => ({ mean, se: 1, low: mean - 1, high: mean + 1 });
  const report = { levels: [
    { level: "survey", survey: "March visit", survey_date: "2026-03-14", images: 4, units: 4, unit: "image", cells: 16, cells_reviewed: 4, raw: { Background: fig(60), Ferny: fig(40) } },
    { level: "survey", survey: null, survey_date: null, images: 1, units: 1, unit: "image", cells: 4, cells_reviewed: 0, raw: { Background: null, Ferny: null } },
    { level: "transect", site: "North", survey: "2026-03-14", survey_date: "2026-03-14", transect: "T1", images: 2, units: 2, unit: "image", cells: 8, cells_reviewed: 0, raw: { Background: fig(100), Ferny: fig(0) } },
  ] };
  const classes = [{ name: "Background" }, { name: "Ferny" }];
  const bySurvey = levelRows(report, "survey", classes);
  assert.equal(bySurvey.length, 1, "a survey without cover is left out");
  assert.deepEqual(bySurvey[0], { label: "March visit (2026-03-14)", sub: "4 images · 4 of 16 cells reviewed", after: "", values: [60, 40] });
  assert.equal(levelRows(report, "transect", classes)[0].label, "North · 2026-03-14 · T1");
  assert.equal(surveyLabel({ survey: null }), "(no survey)");
});
