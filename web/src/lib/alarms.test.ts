// The banner's alarm conditions and their list: priorities, acknowledgement, clearing, the log.
import { describe, expect, it } from "vitest";
import { alarms, conditions, type AlarmInputs } from "./alarms.svelte";
import type { StateMessage } from "./stream";

function state(over: Partial<StateMessage> = {}): StateMessage {
  return {
    type: "state", seq: 1, server_time_unix_s: 0, connected: true, alive: true,
    controller_heartbeat_age_s: 0.001, server_heartbeat_age_s: 0.001, state: "IDLE", mode: "hold",
    estop_active: false, latched_fault: false, faults: [],
    timing: { missed_10s: 0, p99_lateness_us_10s: 20, max_lateness_us_10s: 40 },
    supply_pressure_pa: 3.5e6, limits: null, trial: null, supervisor: { state: "running", restarts: 0 },
    ...over,
  };
}

function inputs(over: Partial<AlarmInputs> = {}): AlarmInputs {
  return {
    connected: true, problem: null, everConnected: true, graceOver: true, state: state(),
    notResponding: false, heartbeatAgeS: 0.001, restartSeenAt: 0, restarts: 0, now: 1e12, ...over,
  };
}

describe("conditions", () => {
  it("is quiet for a healthy station", () => {
    expect(conditions(inputs())).toEqual([]);
  });

  it("names every latched fault with its sentence, at high priority", () => {
    const text = "elbow flexion torque 21.3 N m > 20 N m limit at 12.4 s, block 3";
    const c = conditions(inputs({ state: state({ latched_fault: true, faults: [{ name: "TORQUE_LIMIT", text, value: 21.3, threshold: 20, unit: "N m", joint: "q4", t_s: 12.4 }] }) }));
    expect(c).toEqual([{ key: "fault:TORQUE_LIMIT", priority: "high", text: `Fault TORQUE_LIMIT: ${text}` }]);
  });

  it("raises a late server heartbeat, but not the one an e-stop withholds on purpose", () => {
    const late = conditions(inputs({ state: state({ server_heartbeat_age_s: 0.2 }) }));
    expect(late.map((a) => a.key)).toEqual(["hb-late-server"]);
    const withheld = conditions(inputs({ state: state({ server_heartbeat_age_s: 0.2, estop_active: true }) }));
    expect(withheld.map((a) => a.key)).not.toContain("hb-late-server");
    expect(withheld.map((a) => a.key)).toContain("estop");
  });

  it("orders the kinds of alarm by priority", () => {
    const c = conditions(inputs({
      notResponding: true,
      restartSeenAt: 1e12 - 1000, restarts: 2,
      state: state({ estop_active: true, timing: { missed_10s: 3, p99_lateness_us_10s: 900, max_lateness_us_10s: 2000 }, supply_pressure_pa: 2.0e6 }),
    }));
    const by = Object.fromEntries(c.map((x) => [x.key, x.priority]));
    expect(by).toEqual({ "not-responding": "high", estop: "high", missed: "medium", "supply-low": "medium", restarted: "low" });
    expect(c.find((x) => x.key === "supply-low")?.text).toBe("Supply pressure low: 2.00 MPa < 3.00 MPa");
  });

  it("shows only the lost connection while disconnected, after the first watchdog time", () => {
    expect(conditions(inputs({ connected: false, everConnected: false, graceOver: false }))).toEqual([]);
    const c = conditions(inputs({ connected: false }));
    expect(c.map((x) => [x.key, x.priority])).toEqual([["connection", "high"]]);
    expect(c[0].text).toMatch(/^Connection to the console lost/);
  });
});

describe("alarms", () => {
  it("acknowledges without clearing, clears when the condition goes, and logs it all", () => {
    const estop = { key: "estop", priority: "high" as const, text: "Emergency stop active" };
    const missed = { key: "missed", priority: "medium" as const, text: "1 missed loop deadline" };
    alarms.update([missed, estop], 1000);
    expect(alarms.sorted.map((a) => a.key)).toEqual(["estop", "missed"]);
    expect(alarms.flashing).toBe(true);
    alarms.ack("estop", "operator");
    expect(alarms.flashing).toBe(false);
    expect(alarms.active.length).toBe(2); // still listed
    alarms.update([missed], 2000);
    expect(alarms.active.map((a) => a.key)).toEqual(["missed"]);
    const entry = alarms.log.find((e) => e.key === "estop");
    expect(entry?.ackedBy).toBe("operator");
    expect(entry?.clearedAt).toBe(new Date(2000).toISOString());
    expect(alarms.log.find((e) => e.key === "missed")?.clearedAt).toBeNull();
  });
});
