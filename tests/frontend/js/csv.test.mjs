import { test } from "node:test";
import assert from "node:assert/strict";
import { parseCsv } from "../../../frontend/js/csv.js";
import { checkMetadataCsv, isMetadataCsv } from "../../../frontend/js/metadata-csv.js";

test("parseCsv keys rows by the header", () => {
  assert.deepEqual(parseCsv("filename,site\na.jpg,North\nb.jpg,South\n"), [
    { filename: "a.jpg", site: "North" },
    { filename: "b.jpg", site: "South" },
  ]);
});

test("parseCsv follows RFC 4180 quoting: commas, doubled quotes and line breaks inside quotes", () => {
  const rows = parseCsv('name,note\n"Reef, east","said ""dense"""\n"two\nlines",x');
  assert.deepEqual(rows, [
    { name: "Reef, east", note: 'said "dense"' },
    { name: "two\nlines", note: "x" },
  ]);
});

test("parseCsv reads CRLF and CR line ends, skips blank lines and fills missing fields", () => {
  assert.deepEqual(parseCsv("a,b\r\n1,2\r\n\r\n3\r4,5"), [
    { a: "1", b: "2" },
    { a: "3", b: "" },
    { a: "4", b: "5" },
  ]);
});

test("parseCsv of a header alone, or nothing, is no rows", () => {
  assert.deepEqual(parseCsv("filename,site\n"), []);
  assert.deepEqual(parseCsv(""), []);
});

const csvFile = (text, name = "meta.csv") => new File([text], name, { type: "text/csv" });

test("a CSV is metadata only with a filename column", async () => {
  assert.equal(await isMetadataCsv(csvFile("\uFEFF\"Filename\",site\na.jpg,N\n")), true);
  assert.equal(await isMetadataCsv(csvFile("row,col,label\n0,0,1\n", "cells.csv")), false);
});

// The columns the server reads come from its ui-config; a few stand in for them here.
const KNOWN = ["filename", "site", "depth"];

test("checkMetadataCsv says which columns it found and how many rows match the chosen files", async () => {
  const file = csvFile("filename,site,depth,colour\na.jpg,N,3\nb.jpg,S,4\nc.jpg,S,5\n");
  const check = await checkMetadataCsv(file, ["a.jpg", "c.jpg"], KNOWN);
  assert.equal(check.ok, true);
  assert.equal(check.rows, 3);
  assert.equal(check.matched, 2);
  assert.equal(check.message, "Columns found: site, depth. Ignored: colour. 2 of 3 rows match the 2 chosen files.");
});

test("checkMetadataCsv before any photo is chosen counts the rows", async () => {
  const check = await checkMetadataCsv(csvFile("filename\na.jpg\n"), [], KNOWN);
  assert.equal(check.message, "Columns found: none besides filename. 1 row; choose the photos to see which match.");
});

test("checkMetadataCsv refuses a CSV without a filename column, naming what it found", async () => {
  const check = await checkMetadataCsv(csvFile("name,site\na.jpg,N\n"), ["a.jpg"], KNOWN);
  assert.equal(check.ok, false);
  assert.match(check.message, /has no "filename" column \(found: name, site\)/);
});

test("checkMetadataCsv says so when the file cannot be read", async () => {
  const broken = { name: "gone.csv", text: () => Promise.reject(new Error("file was moved")) };
  const check = await checkMetadataCsv(broken, [], KNOWN);
  assert.deepEqual(check, { ok: false, message: "Could not read gone.csv: file was moved" });
});
