// @ts-check
// What a model version's confidence means, from its calibration record (fitted on the
// reviewed cells of photos set aside for scoring). Pure: no DOM, unit-tested.

/**
 * @param {{checked?: boolean, cells?: number, images?: number, ece?: number,
 *   ece_before?: number, why?: string} | null | undefined} calibration
 * @returns {string}
 */
export function confidenceText(calibration) {
  if (!calibration) {
    return "Not checked yet: its maps were made before confidence was checked against reviewed cells.";
  }
  if (!calibration.checked) {
    return `Not checked yet (${calibration.why || "too few reviewed cells set aside for scoring"}). ` +
      "Until then a cell's confidence ranks cells from surest to least sure; it is not how often the model is right.";
  }
  const photos = calibration.images === 1 ? "photo" : "photos";
  const gap = ((calibration.ece ?? 0) * 100).toFixed(1);
  const before = ((calibration.ece_before ?? 0) * 100).toFixed(1);
  return `Checked on ${calibration.cells} reviewed cells of ${calibration.images} ${photos} set aside for scoring: ` +
    `a cell shown at 80 % is right about 80 % of the time, give or take ${gap} points on photos the check did not use ` +
    `(${before} points before the adjustment).`;
}
