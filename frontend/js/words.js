// Counts in words, for every count a screen shows: "1 image", "2 images".

/** ``n`` and the noun that fits it: plural(1, "image") is "1 image". */
export function plural(n, one, many = `${one}s`) {
  return `${n} ${n === 1 ? one : many}`;
}
