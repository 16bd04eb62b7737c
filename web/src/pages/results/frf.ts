// Helpers of the frequency-response plots: a bandwidth drawn as a vertical line through the
// curve (two extra points at the bandwidth's frequency, the curves interpolated there).

export interface Marked {
  x: number[];
  ys: number[][];
  marker: (number | null)[];
}

/** Insert frequency `at` (twice) into `x` (ascending), the curves `ys` interpolated there, and
 * a marker series that is null except for a vertical line from `lo` to `hi` at `at`. Without
 * `at` (or outside `x`) the marker is all null. */
export function markFrequency(x: number[], ys: number[][], at: number | null, lo: number, hi: number): Marked {
  const none = x.map(() => null);
  if (at === null || x.length < 2 || at <= x[0] || at >= x[x.length - 1]) {
    return { x, ys, marker: none };
  }
  const i = x.findIndex((v) => v >= at);
  const w = (at - x[i - 1]) / (x[i] - x[i - 1]);
  const xs = [...x.slice(0, i), at, at, ...x.slice(i)];
  const curves = ys.map((y) => {
    const v = y[i - 1] + w * (y[i] - y[i - 1]);
    return [...y.slice(0, i), v, v, ...y.slice(i)];
  });
  const marker: (number | null)[] = xs.map(() => null);
  marker[i] = lo;
  marker[i + 1] = hi;
  return { x: xs, ys: curves, marker };
}

/** A phase axis range in whole quarter turns around the data, at most two turns down. */
export function phaseRange(phase: number[]): [number, number] {
  const lo = Math.min(...phase, -90);
  return [Math.max(-720, Math.floor(lo / 90) * 90), 90];
}
