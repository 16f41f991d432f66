// The retraining policy's training settings, as the policy card edits them.

// [key, label, min, max]; the defaults come from the server (policy.defaults.train_params,
// and policy.defaults.finetune_params for a retraining that continues from the serving model).
export const TRAIN_FIELDS = [["epochs", "epochs", 1, 1000], ["patch_size", "patch size (px)", 16, 1024]];

/** A kind's train_params from its stored ones and the form's fields: a filled field sets
 *  its setting, an empty one leaves it to the default. */
export function trainParams(stored, fieldValue) {
  const params = { ...(stored || {}) };
  for (const [key] of TRAIN_FIELDS) {
    const value = String(fieldValue(key) ?? "").trim();
    if (value === "") delete params[key];
    else params[key] = Number(value);
  }
  return params;
}
