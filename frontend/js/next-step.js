// The project's next step, decided in one place from where it stands (the counts of
// GET /projects/{id}/progress): the gallery's step bar and primary button, the upload
// screen's link when an upload finishes and a finished Train's link all read it, so no
// prompt points somewhere the project has already been. No DOM here (node tests).

export const STEP_KEYS = ["upload", "tag", "train", "predict", "review", "cover"];

const plural = (n, one, many = `${one}s`) => `${n} ${n === 1 ? one : many}`;

/**
 * {key, text, action, href} of the step that comes next for `p` ({images, unmappable,
 * tagged, models, predicted, reviewed_cells, training}; `images` counts only the photos a
 * model can map); `keys`: how many classes have a tag key.
 * Photos without a tag block nothing once a model exists: it predicts them.
 */
export function nextStep(p, { pid, keys = 9 }) {
  const at = (screen) => `#/p/${pid}/${screen}`;
  const untagged = p.images - p.tagged;
  if (p.images === 0 && p.unmappable > 0) {
    return { key: "upload", text: `No model can map the ${plural(p.unmappable, "photo")} uploaded so far (the gallery says why): upload full-size photos.`, action: "Upload photos", href: at("upload") };
  }
  if (p.images === 0) {
    return { key: "upload", text: "Upload your survey photos: a folder with one subfolder per class arrives tagged.", action: "Upload photos", href: at("upload") };
  }
  if (p.models === 0) {
    if (p.training) {
      return { key: "train", text: "The first model is training; its patch maps follow when it finishes.", action: "Follow the training", href: at("jobs") };
    }
    if (p.tagged === 0) {
      return { key: "tag", text: `Tag each photo with its main class (keys 1–${keys} in the gallery); the models learn from those tags.`, action: "Tag photos in the gallery", href: at("gallery") };
    }
    if (untagged > 0) {
      return { key: "tag", text: `${plural(untagged, "photo")} of ${p.images} ${untagged === 1 ? "has" : "have"} no tag yet: tag them, or press Train to learn from the ${p.tagged} tagged.`, action: `Tag the ${plural(untagged, "untagged photo")}`, href: at("gallery") };
    }
    return { key: "train", text: `All ${plural(p.images, "photo")} are tagged: press Train to make the patch maps.`, action: "Train a model", href: at("models") };
  }
  const waiting = p.images - p.predicted;
  if (waiting > 0) {
    return { key: "predict", text: `${plural(waiting, "photo")} ${waiting === 1 ? "is" : "are"} waiting for a patch map; the Jobs screen follows the predictions.`, action: "Follow the predictions", href: at("jobs") };
  }
  if (p.reviewed_cells === 0) {
    return { key: "review", text: "Every photo has a patch map: review the ones the model is least sure about, and the next training learns from your corrections.", action: "Review patch maps", href: at("review") };
  }
  return { key: "cover", text: `${plural(p.reviewed_cells, "cell")} reviewed: read the seagrass cover report, and review more photos to sharpen it.`, action: "Cover report", href: at("cover") };
}

/**
 * The step bar: [text, done, link] per workflow step and `current`, the index of the
 * next step (nextStep's, not merely the first one not done).
 */
export function workflowSteps(p, { pid, keys = 9 }) {
  const at = (screen) => `#/p/${pid}/${screen}`;
  const list = [
    ["Upload photos", p.images > 0, at("upload")],
    // The gallery shows this bar: tagging happens where it stands.
    [`Tag photos (keys 1–${keys})`, p.tagged > 0 && (p.tagged === p.images || p.models > 0), null],
    ["Press Train", p.models > 0, at("models")],
    ["Every photo predicted", p.models > 0 && p.predicted >= p.images, at("jobs")],
    ["Review patch maps", p.reviewed_cells > 0, at("review")],
    ["Cover report", false, at("cover")],
  ];
  return { list, current: STEP_KEYS.indexOf(nextStep(p, { pid, keys }).key) };
}
