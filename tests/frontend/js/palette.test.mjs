import { test } from "node:test";
import assert from "node:assert/strict";
import { classCodes, defaultColour, hexToRgb, inkFor, heat } from "../../../frontend/js/palette.js";

test("classCodes gives each class its first letter when the letters differ", () => {
  assert.deepEqual(classCodes(["Background", "Dense", "Sparse"]), ["B", "D", "S"]);
});

test("classCodes adds letters where names share the first one", () => {
  assert.deepEqual(classCodes(["Seagrass", "Sand", "Sponge"]), ["S", "Sa", "Sp"]);
});

test("classCodes numbers codes that letters cannot tell apart", () => {
  assert.deepEqual(classCodes(["A", "A", "A"]), ["A", "A2", "A3"]);
});

test("classCodes ignores punctuation and falls back to ? for names without letters", () => {
  assert.deepEqual(classCodes(["  dense!", "", null, "++"]), ["D", "?", "?2", "?3"]);
  assert.deepEqual(classCodes(["Énfer", "émeraude"]), ["É", "Ém"]);
});

test("codes are unique for any list of names", () => {
  const names = ["Posidonia", "Posidonia", "Padina", "P", "p", "Halophila", "Halodule", "Halo"];
  const codes = classCodes(names);
  assert.equal(new Set(codes).size, names.length);
});

test("class 0 takes the background colour and the others cycle through the palette", () => {
  const palette = { background: "#111111", colours: ["#aa0000", "#00bb00", "#0000cc"] };
  assert.equal(defaultColour(0, palette), "#111111");
  assert.equal(defaultColour(1, palette), "#aa0000");
  assert.equal(defaultColour(3, palette), "#0000cc");
  assert.equal(defaultColour(4, palette), "#aa0000");
});

test("hexToRgb reads 6- and 3-digit colours and greys out anything else", () => {
  assert.deepEqual(hexToRgb("#009E73"), [0, 158, 115]);
  assert.deepEqual(hexToRgb("fff"), [255, 255, 255]);
  assert.deepEqual(hexToRgb("not a colour"), [128, 128, 128]);
});

test("inkFor picks the ink that reads on the colour", () => {
  assert.equal(inkFor("#000000"), "#fff");
  assert.equal(inkFor("#F0E442"), "#111");
});

test("heat runs from light sand to deep teal and clamps outside 0..1", () => {
  assert.equal(heat(0), "rgb(247, 245, 238)");
  assert.equal(heat(1), "rgb(10, 60, 84)");
  assert.equal(heat(-3), heat(0));
  assert.equal(heat(7), heat(1));
});
