import { describe, expect, it } from "vitest";
import { markFrequency, phaseRange } from "./frf";

describe("markFrequency", () => {
  it("inserts the frequency twice with the curves interpolated and a vertical marker", () => {
    const m = markFrequency([1, 10, 100], [[0, -2, -10]], 55, -20, 5);
    expect(m.x).toEqual([1, 10, 55, 55, 100]);
    expect(m.ys[0]).toEqual([0, -2, -6, -6, -10]);
    expect(m.marker).toEqual([null, null, -20, 5, null]);
  });
  it("leaves the data alone for a missing or outside bandwidth", () => {
    expect(markFrequency([1, 10], [[0, 1]], null, 0, 1).marker).toEqual([null, null]);
    expect(markFrequency([1, 10], [[0, 1]], 20, 0, 1).x).toEqual([1, 10]);
  });
});

describe("phaseRange", () => {
  it("rounds down to a quarter turn and stops at two turns", () => {
    expect(phaseRange([-10, -200])).toEqual([-270, 90]);
    expect(phaseRange([-5000])).toEqual([-720, 90]);
  });
});
