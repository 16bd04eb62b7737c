// The y range of the live strip charts (LiveChart.svelte): nice tick steps, and a range that
// follows the traces with hysteresis, so that the chart's frame (grid, ticks, limit lines) is
// repainted only when the range really changes.

/** A "nice" tick step (1, 2 or 5 times a power of ten) for about `n` ticks over `span`. */
export function niceStep(span: number, n: number): number {
  if (!(span > 0) || !Number.isFinite(span)) return 1;
  const raw = span / Math.max(1, n);
  const p = Math.pow(10, Math.floor(Math.log10(raw)));
  const f = raw / p;
  return (f <= 1 ? 1 : f <= 2 ? 2 : f <= 5 ? 5 : 10) * p;
}

/**
 * The range to show for traces spanning [lo, hi], given the range shown now (NaN: none yet).
 * Kept while the traces are inside it and use at least a third of it; else a new range on
 * nice ticks around the traces with a quarter of headroom, never narrower than `minSpan`.
 * Returns null when the range is kept (or there is no finite value).
 */
export function nextRange(lo: number, hi: number, shown: [number, number], minSpan: number): [number, number] | null {
  if (!(hi >= lo) || !Number.isFinite(lo) || !Number.isFinite(hi)) return null;
  const [yMin, yMax] = shown;
  const span = Math.max(hi - lo, minSpan);
  if (lo >= yMin && hi <= yMax && span >= (yMax - yMin) / 3) return null;
  const mid = (lo + hi) / 2;
  const half = (span / 2) * 1.25;
  const step = niceStep(2 * half, 4);
  return [Math.floor((mid - half) / step) * step, Math.ceil((mid + half) / step) * step];
}

/** Smallest and largest finite value of the arrays ([Infinity, -Infinity] when none). */
export function extent(arrays: ArrayLike<number>[]): [number, number] {
  let lo = Infinity;
  let hi = -Infinity;
  for (const y of arrays) {
    for (let i = 0; i < y.length; i++) {
      const v = y[i];
      if (v < lo) lo = v;
      if (v > hi) hi = v;
    }
  }
  return [lo, hi];
}
