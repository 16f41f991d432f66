// Counts shown before a job starts: how many images, how many tagged, per class.

import { loadImages } from "./data.js";

export async function imageStats(project) {
  const items = await loadImages(project.id);
  const perClass = new Array(project.classList.length).fill(0);
  let tagged = 0;
  for (const it of items) {
    if (it.label !== null && it.label !== undefined) {
      tagged += 1;
      perClass[it.label] = (perClass[it.label] || 0) + 1;
    }
  }
  return { total: items.length, tagged, perClass };
}
