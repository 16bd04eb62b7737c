// Chart buffers of the live plots: a fixed-capacity ring of samples (time in a Float64Array, one
// Float32Array per kept channel) fed with decoded sample frames, and a window of the last
// seconds as uPlot aligned data, min/max-decimated to at most the chart's pixel width so a
// 10 s window at 1 kHz costs nothing to draw.
import type { SampleFrame } from "./stream";

export type AlignedData = [Float64Array, ...Float64Array[]];

export class RingBuffer {
  readonly capacity: number;
  /** The channel names kept, in column order. */
  readonly names: string[];
  private readonly t: Float64Array;
  private readonly cols: Float32Array[];
  private head = 0; // next write position
  private count = 0;
  /** Column of each hello channel index (-1: not kept); set by `setChannels`. */
  private colOf: Int32Array = new Int32Array(0);

  /**
   * @param names channels to keep (by name)
   * @param capacity samples kept per channel (e.g. 12 s at 1 kHz = 12000)
   */
  constructor(names: string[], capacity: number) {
    if (!Number.isInteger(capacity) || capacity < 2) {
      throw new RangeError(`ring capacity ${capacity} must be an integer >= 2`);
    }
    this.names = [...names];
    this.capacity = capacity;
    this.t = new Float64Array(capacity);
    this.cols = names.map(() => new Float32Array(capacity));
  }

  /** Map the stream's channel list (hello) to the kept columns; clears the buffer. */
  setChannels(helloNames: string[]): void {
    this.colOf = new Int32Array(helloNames.length).fill(-1);
    helloNames.forEach((n, i) => {
      this.colOf[i] = this.names.indexOf(n);
    });
    this.clear();
  }

  clear(): void {
    this.head = 0;
    this.count = 0;
  }

  get length(): number {
    return this.count;
  }

  /** Newest time (s since tick 0), or NaN when empty. */
  get newestT(): number {
    return this.count === 0 ? NaN : this.t[(this.head - 1 + this.capacity) % this.capacity];
  }

  /** Append the frame's rows; channels not kept are skipped, kept ones missing are NaN. */
  push(frame: SampleFrame): void {
    const n = frame.n;
    if (n === 0) return;
    // a new segment (controller restarted: time went backwards): start again
    if (this.count > 0 && frame.t[0] < this.newestT) this.clear();
    const src: (Float32Array | null)[] = this.cols.map(() => null);
    for (let k = 0; k < frame.channels.length; k++) {
      const col = frame.channels[k] < this.colOf.length ? this.colOf[frame.channels[k]] : -1;
      if (col >= 0) src[col] = frame.values[k];
    }
    // only the last `capacity` rows of a huge frame matter
    const start = n > this.capacity ? n - this.capacity : 0;
    for (let i = start; i < n; i++) {
      const p = this.head;
      this.t[p] = frame.t[i];
      for (let c = 0; c < this.cols.length; c++) {
        const s = src[c];
        this.cols[c][p] = s === null ? NaN : s[i];
      }
      this.head = (p + 1) % this.capacity;
    }
    this.count = Math.min(this.capacity, this.count + (n - start));
  }

  /** Physical index of the logical index i (0 = oldest). */
  private at(i: number): number {
    return (this.head - this.count + i + 2 * this.capacity) % this.capacity;
  }

  /**
   * The last `seconds` (ending at the newest sample) as uPlot aligned data [t, col0, col1, ...]
   * (Float64Array each), with at most `maxPoints` points: when more samples fall in the window,
   * each of maxPoints/2 buckets yields two points holding its min and its max per channel (in
   * the order they occurred), so peaks survive. `scale` multiplies the values of each column
   * (e.g. rad -> deg), default 1.
   */
  window(seconds: number, maxPoints: number, scale?: number[]): AlignedData {
    const ncol = this.cols.length;
    if (this.count === 0) return [new Float64Array(0), ...this.cols.map(() => new Float64Array(0))];
    const tEnd = this.newestT;
    const tStart = tEnd - seconds;
    // first logical index with t >= tStart (binary search; t is increasing)
    let lo = 0;
    let hi = this.count - 1;
    while (lo < hi) {
      const mid = (lo + hi) >> 1;
      if (this.t[this.at(mid)] < tStart) lo = mid + 1;
      else hi = mid;
    }
    const first = lo;
    const m = this.count - first;
    const k = (c: number): number => (scale === undefined ? 1 : (scale[c] ?? 1));
    const limit = Math.max(2, Math.floor(maxPoints));
    if (m <= limit) {
      const x = new Float64Array(m);
      const ys = this.cols.map(() => new Float64Array(m));
      for (let i = 0; i < m; i++) {
        const p = this.at(first + i);
        x[i] = this.t[p];
        for (let c = 0; c < ncol; c++) ys[c][i] = this.cols[c][p] * k(c);
      }
      return [x, ...ys];
    }
    const buckets = Math.floor(limit / 2);
    const x = new Float64Array(2 * buckets);
    const ys = this.cols.map(() => new Float64Array(2 * buckets));
    for (let b = 0; b < buckets; b++) {
      const i0 = first + Math.floor((b * m) / buckets);
      const i1 = first + Math.floor(((b + 1) * m) / buckets); // exclusive
      x[2 * b] = this.t[this.at(i0)];
      x[2 * b + 1] = this.t[this.at(i1 - 1)];
      for (let c = 0; c < ncol; c++) {
        const col = this.cols[c];
        let mn = Infinity;
        let mx = -Infinity;
        let imn = i0;
        let imx = i0;
        for (let i = i0; i < i1; i++) {
          const v = col[this.at(i)];
          if (v < mn) {
            mn = v;
            imn = i;
          }
          if (v > mx) {
            mx = v;
            imx = i;
          }
        }
        if (mn === Infinity) {
          mn = NaN; // the bucket holds only NaN
          mx = NaN;
        }
        const s = k(c);
        if (imn <= imx) {
          ys[c][2 * b] = mn * s;
          ys[c][2 * b + 1] = mx * s;
        } else {
          ys[c][2 * b] = mx * s;
          ys[c][2 * b + 1] = mn * s;
        }
      }
    }
    return [x, ...ys];
  }
}
