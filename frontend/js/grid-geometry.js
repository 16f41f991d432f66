// The grid's geometry and label values, without the canvas: loadable anywhere (the
// browser tests and Node's unit tests import it directly).

/** (start, stop) of each of `parts` near-equal chunks of range(length), as ml.grid.split_bounds
 *  (numpy's array_split: the first length % parts chunks are one longer). */
export function splitBounds(length, parts) {
  const base = Math.floor(length / parts);
  const extra = length % parts;
  const out = [];
  let start = 0;
  for (let i = 0; i < parts; i++) {
    const stop = start + base + (i < extra ? 1 : 0);
    out.push([start, stop]);
    start = stop;
  }
  return out;
}

/** The label value of a cell a reviewer marked as hidden (a fish, the frame): the
 *  server's UNCLASSIFIED. Drawn grey with "?", never counted as a class. */
export const UNCLASSIFIED = -1;
