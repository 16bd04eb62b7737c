// The editor's block bodies: only the kind's fields go to the API, an empty number is sent as
// null (so the API names the field), and stored blocks come back into the form unchanged.
import { describe, expect, it } from "vitest";
import { apiFields, bodyOf, draftOf, newBlock, num, summary } from "./blocks";

describe("bodyOf", () => {
  it("sends a PRBS block's fields and none of a stretch's", () => {
    const b = bodyOf({ ...newBlock("torque_prbs"), amplitude_nm: 4 }) as unknown as Record<string, unknown>;
    expect(b.kind).toBe("torque_prbs");
    expect(b.amplitude_nm).toBe(4);
    expect(b.joints).toEqual(["q4"]);
    expect("amplitude_deg" in b).toBe(false);
    expect("velocity_deg_s" in b).toBe(false);
    expect("duration_s" in b).toBe(false);
  });
  it("sends a rest as a duration without joints", () => {
    const b = bodyOf(newBlock("rest")) as unknown as Record<string, unknown>;
    expect(Object.keys(b).sort()).toEqual(["duration_s", "kind", "repetitions", "rest_after_s"]);
  });
  it("sends an emptied number as null", () => {
    const b = bodyOf({ ...newBlock("cycloid"), hold_s: null }) as unknown as Record<string, unknown>;
    expect(b.hold_s).toBeNull();
  });
  it("round-trips a stored block", () => {
    const stored = bodyOf({ ...newBlock("ramp_and_hold"), amplitude_deg: -15, velocity_deg_s: 90 });
    expect(bodyOf(draftOf({ ...stored, joints: [4] } as never))).toEqual({ ...stored, joints: ["q4"] });
  });
});

describe("display", () => {
  it("places a stretch's errors at its fields only", () => {
    expect(apiFields("ramp_and_hold")).toContain("velocity_deg_s");
    expect(apiFields("ramp_and_hold")).not.toContain("amplitude_nm");
  });
  it("rounds for reading without losing small values", () => {
    expect(num(-20.053523)).toBe("-20.05");
    expect(num(0.005)).toBe("0.005");
    expect(num(57.29578)).toBe("57.3");
  });
  it("summarises a PRBS with its units", () => {
    expect(summary(bodyOf({ ...newBlock("torque_prbs"), amplitude_nm: 3 }))).toBe(
      "q4: ±3 N m, 10 bits, bit 0.005 s, 1 period(s)",
    );
  });
});
