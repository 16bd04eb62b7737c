import { describe, expect, it } from "vitest";
import { extent, nextRange, niceStep } from "./livescale";

describe("niceStep", () => {
  it("gives 1, 2 or 5 times a power of ten", () => {
    expect(niceStep(10, 5)).toBe(2);
    expect(niceStep(1, 4)).toBeCloseTo(0.5);
    expect(niceStep(0.03, 4)).toBeCloseTo(0.01);
    expect(niceStep(700, 4)).toBe(200);
  });
  it("survives a zero or non-finite span", () => {
    expect(niceStep(0, 4)).toBe(1);
    expect(niceStep(NaN, 4)).toBe(1);
  });
});

describe("nextRange", () => {
  it("makes a first range around the traces, on ticks, with headroom", () => {
    const r = nextRange(2, 8, [NaN, NaN], 1);
    expect(r).not.toBeNull();
    const [lo, hi] = r!;
    expect(lo).toBeLessThan(2);
    expect(hi).toBeGreaterThan(8);
    const step = niceStep(hi - lo, 4);
    expect(Math.abs(lo / step - Math.round(lo / step))).toBeLessThan(1e-9);
  });
  it("keeps the range while the traces stay inside and use a third of it", () => {
    const [lo, hi] = nextRange(2, 8, [NaN, NaN], 1)!;
    expect(nextRange(3, 7, [lo, hi], 1)).toBeNull();
    expect(nextRange(2.5, 7.5, [lo, hi], 1)).toBeNull();
  });
  it("grows at once when a trace leaves the range", () => {
    const r = nextRange(2, 30, [0, 10], 1);
    expect(r).not.toBeNull();
    expect(r![1]).toBeGreaterThanOrEqual(30);
    expect(r![0]).toBeLessThanOrEqual(2);
  });
  it("shrinks when the traces use under a third of it", () => {
    const r = nextRange(4.9, 5.1, [0, 10], 1);
    expect(r).not.toBeNull();
    expect(r![1] - r![0]).toBeLessThan(10 / 3 + 1);
    expect(r![0]).toBeLessThanOrEqual(4.9);
    expect(r![1]).toBeGreaterThanOrEqual(5.1);
  });
  it("never shows less than the minimum span (sensor noise is not blown up)", () => {
    const r = nextRange(5.0, 5.001, [NaN, NaN], 2)!;
    expect(r[1] - r[0]).toBeGreaterThanOrEqual(2);
  });
  it("keeps no range from no finite value", () => {
    expect(nextRange(Infinity, -Infinity, [NaN, NaN], 1)).toBeNull();
  });
});

describe("extent", () => {
  it("skips NaN gaps", () => {
    expect(extent([Float64Array.from([NaN, 3, -1]), Float64Array.from([7, NaN])])).toEqual([-1, 7]);
  });
});
