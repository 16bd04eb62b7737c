// The chart ring buffer: wraparound, the time window, min/max decimation.
import { describe, expect, it } from "vitest";
import { RingBuffer } from "./ringbuffer";
import { decodeFrame, encodeFrame, type SampleFrame } from "./stream";

function frame(t0: number, n: number, f: (t: number) => number[], channels = [0, 1], dt = 0.001): SampleFrame {
  const t = Array.from({ length: n }, (_, i) => t0 + i * dt);
  const cols = channels.map((_, k) => t.map((ti) => f(ti)[k]));
  return decodeFrame(encodeFrame({ seq: 1, epochUnixS: 0, channels, t, values: cols }));
}

function ring(cap: number): RingBuffer {
  const r = new RingBuffer(["a", "b"], cap);
  r.setChannels(["a", "b", "c"]);
  return r;
}

describe("RingBuffer", () => {
  it("keeps the newest samples when it wraps around", () => {
    const r = ring(10);
    r.push(frame(0, 7, (t) => [t * 1000, -t * 1000]));
    r.push(frame(0.007, 7, (t) => [t * 1000, -t * 1000]));
    expect(r.length).toBe(10);
    const [x, a, b] = r.window(100, 1000);
    expect(x.length).toBe(10);
    expect([...a].map(Math.round)).toEqual([4, 5, 6, 7, 8, 9, 10, 11, 12, 13]);
    expect(Math.round(b[9])).toBe(-13);
    for (let i = 1; i < x.length; i++) expect(x[i]).toBeGreaterThan(x[i - 1]);
  });

  it("keeps only the last capacity rows of a frame larger than the ring", () => {
    const r = ring(5);
    r.push(frame(0, 12, (t) => [t * 1000, 0]));
    const [, a] = r.window(100, 100);
    expect([...a].map(Math.round)).toEqual([7, 8, 9, 10, 11]);
  });

  it("returns the window of the last seconds", () => {
    const r = ring(20000);
    r.push(frame(0, 5000, (t) => [t, 0])); // 0 .. 4.999 s
    const [x] = r.window(1.0, 100000);
    expect(x.length).toBe(1001);
    expect(x[0]).toBeCloseTo(3.999, 9);
    expect(x[x.length - 1]).toBeCloseTo(4.999, 9);
  });

  it("decimates to at most maxPoints and keeps every bucket's min and max", () => {
    const r = ring(20000);
    // a sine with one positive and one negative spike of a single sample each
    r.push(frame(0, 10000, (t) => {
      const i = Math.round(t * 1000);
      const v = i === 3333 ? 50 : i === 7777 ? -40 : Math.sin(t * 2 * Math.PI);
      return [v, i];
    }));
    const [x, a, b] = r.window(10, 500);
    expect(x.length).toBeLessThanOrEqual(500);
    expect(x.length).toBe(500);
    expect(Math.max(...a)).toBe(50);
    expect(Math.min(...a)).toBe(-40);
    expect(Math.min(...b)).toBe(0);
    expect(Math.max(...b)).toBe(9999);
    for (let i = 1; i < x.length; i++) expect(x[i]).toBeGreaterThanOrEqual(x[i - 1]);
  });

  it("scales columns and fills channels absent from a frame with NaN", () => {
    const r = ring(10);
    r.push(frame(0, 3, () => [2], [0]));
    const [, a, b] = r.window(10, 100, [10, 1]);
    expect([...a]).toEqual([20, 20, 20]);
    expect(b.every(Number.isNaN)).toBe(true);
  });

  it("starts again when time goes backwards (a new controller segment)", () => {
    const r = ring(100);
    r.push(frame(5, 10, () => [1, 1]));
    r.push(frame(0, 3, () => [2, 2]));
    expect(r.length).toBe(3);
  });

  it("refuses a bad capacity", () => {
    expect(() => new RingBuffer(["a"], 1)).toThrow(/capacity 1/);
  });
});
