// The merge dialog: another reviewer (or this user in another tab) saved the image first.
// Their changes that touch none of ours are taken as they are; for each cell both changed
// the reviewer picks which label stays.

import { h, dialog } from "./ui.js";
import { mergePlan, mergedLabels } from "./review-edits.js";
import { labelName, savedBySelf, savedByText } from "./review-state.js";

/**
 * Ask how to merge `current` (the server's cells) into `edits` over `base`.
 * Returns {result, labels}: result "merge", "theirs" or null (dismissed), labels the
 * merged working copy either way.
 */
export async function askMerge({ current, base, edits, version, cols, classes, me }) {
  const n = base.length;
  const theirs = new Array(n).fill(null);
  for (const c of current.cells) theirs[c.row * cols + c.col] = c.label;
  const name = (l) => labelName(classes, l);
  const mineSelf = savedBySelf(current, me);
  const them = mineSelf ? "the other tab" : "the other reviewer";
  const plan = mergePlan(base, edits, theirs);
  const choice = new Map();
  const rowsEl = plan.conflicts.map((i) => {
    const sel = h("select", { "aria-label": `Cell row ${Math.floor(i / cols) + 1}, column ${(i % cols) + 1}` },
      h("option", { value: "mine" }, `${mineSelf ? "This tab" : "Mine"}: ${name(edits[i])}`),
      h("option", { value: "theirs" }, `${mineSelf ? "Other tab" : "Theirs"}: ${name(theirs[i])}`));
    choice.set(i, sel);
    return h("tr", {}, h("td", {}, `R${Math.floor(i / cols) + 1} C${(i % cols) + 1}`), h("td", {}, name(base[i])),
      h("td", {}, name(theirs[i])), h("td", {}, name(edits[i])), h("td", {}, sel));
  });
  const body = h("div", { id: "merge-dialog" },
    h("p", {}, `${savedByText(current, me)} while you worked here (version ${version} → ${current.version}).`),
    h("p", {}, `${plan.theirOnly.length} of ${mineSelf ? "that tab's" : "their"} cell changes do not touch yours and are taken as they are.`),
    plan.conflicts.length
      ? h("table", { class: "data merge-table" },
        h("thead", {}, h("tr", {}, h("th", {}, "Cell"), h("th", {}, "Before"), h("th", {}, mineSelf ? "Other tab" : "Theirs"), h("th", {}, mineSelf ? "This tab" : "Mine"), h("th", {}, "Keep"))),
        h("tbody", {}, rowsEl))
      : h("p", {}, `None of ${mineSelf ? "that tab's" : "their"} changes conflicts with yours.`),
  );
  const result = await dialog({ title: `Merge with ${them}'s changes`, body, wide: true,
    buttons: [
      { label: mineSelf ? "Take all of the other tab's" : "Take all of theirs", value: "theirs" },
      { label: "Merge and save", value: "merge", primary: true },
    ] });
  const labels = mergedLabels(edits, theirs, plan, (i) => choice.get(i).value === "theirs", result === "theirs");
  return { result, labels, theirs };
}
