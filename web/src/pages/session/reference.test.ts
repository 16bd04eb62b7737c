// The dry-run plot's reference angle and the wizard's step bookkeeping.
import { describe, expect, it } from "vitest";
import type { Schemas } from "../../lib/api";
import { jointIndex, movedJoints, referenceDeg } from "./reference";
import { clock, doneSteps, firstOpen, type SessionState } from "./steps";

const stretch = {
  name: "s",
  description: "",
  randomize_order: false,
  seed: 0,
  start_pose_deg: [20, 20, 0, 80],
  blocks: [{ kind: "ramp_and_hold", joints: ["q4"], amplitude_deg: 20, velocity_deg_s: 60, hold_s: 0.5, rest_after_s: 0.5, repetitions: 2 }],
} as unknown as Schemas["ProtocolBody"];

describe("referenceDeg", () => {
  it("ramps, holds, returns and rests per repetition", () => {
    const r = referenceDeg(stretch, 3);
    expect(r).not.toBeNull();
    const { t, q } = r!;
    // each repetition: 1/3 s up, 0.5 s hold, 1/3 s down, 0.5 s rest
    expect(t.at(-1)).toBeCloseTo(2 * (2 / 3 + 1), 6);
    expect(Math.max(...q)).toBeCloseTo(100, 6);
    expect(q[0]).toBe(80);
    expect(q.at(-1)).toBeCloseTo(80, 6);
  });
  it("keeps a joint the protocol does not move at its start pose", () => {
    const q = referenceDeg(stretch, 0)!.q;
    expect(Math.min(...q)).toBe(20);
    expect(Math.max(...q)).toBe(20);
  });
  it("has no angle reference for a torque protocol", () => {
    const prbs = { ...stretch, blocks: [{ kind: "torque_prbs", joints: ["q4"], amplitude_nm: 3 }] } as unknown as Schemas["ProtocolBody"];
    expect(referenceDeg(prbs, 3)).toBeNull();
  });
  it("names joints as q1-q4 or 1-4", () => {
    expect(jointIndex("q2")).toBe(1);
    expect(jointIndex(4)).toBe(3);
    expect(jointIndex("q9")).toBeNull();
    expect(movedJoints(stretch.blocks)).toEqual([3]);
  });
});

describe("steps", () => {
  const base = {
    session: { status: "open", readiness: { fit_recorded: true, don_complete: false } },
    checklists: [],
    trials: [],
  } as unknown as SessionState;
  it("resumes at the first step not done", () => {
    expect(doneSteps(base).fit).toBe(true);
    expect(firstOpen(base)).toBe("don");
  });
  it("keeps the don done once the doff is complete (readiness no longer counts it)", () => {
    const st = {
      ...base,
      checklists: [
        { kind: "don", complete: true, started_at: "2026-01-01T10:00:00Z" },
        { kind: "doff", complete: true, started_at: "2026-01-01T11:00:00Z" },
      ],
    } as unknown as SessionState;
    expect(doneSteps(st).don).toBe(true);
    expect(doneSteps(st).doff).toBe(true);
  });
  it("writes durations as a clock", () => {
    expect(clock(65.4)).toBe("1 min 05 s");
    expect(clock(4)).toBe("4 s");
  });
});
