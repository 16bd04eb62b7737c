// The banner's alarms, by IEC 60601-1-8 priority: high (red, flashing: a latched fault, the
// e-stop, the controller not responding, the connection lost), medium (yellow: missed
// deadlines in the last 10 s, low supply pressure, a late heartbeat), low (cyan: information,
// e.g. the controller restarted). Every alarm has its text; an acknowledgement silences the
// flash but the alarm stays listed until its condition clears. The alarm log (raised, cleared,
// acknowledged by whom and when) is kept in memory and in sessionStorage.
import type { StateMessage } from "./stream";
import { HEARTBEAT_LATE_S } from "./telemetry.svelte";

export type Priority = "high" | "medium" | "low";
export const PRIORITY_RANK: Record<Priority, number> = { high: 0, medium: 1, low: 2 };

/** Supply pressure below this is low (Pa): under the pump's low setting (3.5 MPa) with margin. */
export const SUPPLY_LOW_PA = 3.0e6;
/** An informational alarm (restart) stays this long (ms). */
const LOW_HOLD_MS = 30_000;
const LOG_KEY = "limpact.alarmlog";
const LOG_KEEP = 500;

export interface Condition {
  key: string;
  priority: Priority;
  text: string;
}

export interface ActiveAlarm extends Condition {
  since: number; // Date.now() ms
  acked: boolean;
  logId: number;
}

export interface LogEntry {
  id: number;
  key: string;
  priority: Priority;
  text: string;
  raisedAt: string; // ISO
  clearedAt: string | null;
  ackedBy: string | null;
  ackedAt: string | null;
}

export interface AlarmInputs {
  connected: boolean;
  /** Why the connection is down (shown with the alarm). */
  problem: string | null;
  everConnected: boolean;
  /** The first connection attempt has had its watchdog time (no alarm before it). */
  graceOver: boolean;
  state: StateMessage | null;
  notResponding: boolean;
  heartbeatAgeS: number | null;
  /** Date.now() of the last seen increase of the supervisor's restart count, or 0. */
  restartSeenAt: number;
  restarts: number;
  now: number;
}

function mpa(pa: number): string {
  return `${(pa / 1e6).toFixed(2)} MPa`;
}

/** The alarm conditions that hold now (pure: the banner feeds it the telemetry). */
export function conditions(i: AlarmInputs): Condition[] {
  const out: Condition[] = [];
  if (!i.connected) {
    if (!i.everConnected && !i.graceOver) return out;
    out.push({
      key: "connection",
      priority: "high",
      text: i.everConnected
        ? "Connection to the console lost: what is shown below is the last known state"
        : "Connection to the console lost: no telemetry from the server yet",
    });
    return out;
  }
  const st = i.state;
  if (st === null) return out;
  if (st.connected === false) {
    out.push({ key: "no-controller", priority: "high", text: "No controller attached: the station cannot move" });
  }
  if (i.notResponding) {
    out.push({
      key: "not-responding",
      priority: "high",
      text: "Controller not responding: its heartbeat stopped (the banner's Heartbeat shows its age)",
    });
  }
  if (st.estop_active) {
    out.push({ key: "estop", priority: "high", text: "Emergency stop active: power is off until a fault reset" });
  }
  for (const f of st.faults ?? []) {
    if (f.name === "ESTOP" && st.estop_active) continue;
    out.push({ key: `fault:${f.name}`, priority: "high", text: `Fault ${f.name}: ${f.text}` });
  }
  if (st.latched_fault && (st.faults ?? []).length === 0 && !st.estop_active) {
    out.push({ key: "fault:latched", priority: "high", text: `Fault latched (state ${st.state ?? "unknown"})` });
  }
  const missed = st.timing?.missed_10s ?? 0;
  if (missed > 0) {
    out.push({
      key: "missed",
      priority: "medium",
      text: `${missed} missed loop deadline${missed === 1 ? "" : "s"} in the last 10 s`,
    });
  }
  if (st.connected !== false && st.supply_pressure_pa !== null && st.supply_pressure_pa < SUPPLY_LOW_PA) {
    out.push({
      key: "supply-low",
      priority: "medium",
      text: `Supply pressure low: ${mpa(st.supply_pressure_pa)} < ${mpa(SUPPLY_LOW_PA)}`,
    });
  }
  // late: as the server last saw it (not aged here: the 10 Hz state messages would age it
  // by up to 100 ms between them)
  const hb = st.controller_heartbeat_age_s;
  if (!i.notResponding && hb !== null && hb > HEARTBEAT_LATE_S) {
    out.push({
      key: "hb-late",
      priority: "medium",
      text: `Controller heartbeat late (over ${(HEARTBEAT_LATE_S * 1000).toFixed(0)} ms old)`,
    });
  } else if (
    // after an e-stop the server withholds its heartbeat on purpose until the reset (a second
    // way to the safe state, docs/safety.md): that is not an alarm of its own
    !st.estop_active &&
    st.server_heartbeat_age_s !== null &&
    st.server_heartbeat_age_s > HEARTBEAT_LATE_S
  ) {
    out.push({
      key: "hb-late-server",
      priority: "medium",
      text: `Server heartbeat to the controller late (over ${(HEARTBEAT_LATE_S * 1000).toFixed(0)} ms old)`,
    });
  }
  if (i.restartSeenAt > 0 && i.now - i.restartSeenAt < LOW_HOLD_MS) {
    out.push({
      key: "restarted",
      priority: "low",
      text: `Controller restarted (${i.restarts} restart${i.restarts === 1 ? "" : "s"} since the server started)`,
    });
  }
  return out;
}

function loadLog(): LogEntry[] {
  try {
    const raw = sessionStorage.getItem(LOG_KEY);
    return raw ? (JSON.parse(raw) as LogEntry[]) : [];
  } catch {
    return [];
  }
}

class Alarms {
  active = $state<ActiveAlarm[]>([]);
  log = $state<LogEntry[]>(loadLog());
  private nextId = this.log.reduce((m, e) => Math.max(m, e.id), 0) + 1;

  /** Active alarms by priority (high first), newest first within a priority. */
  get sorted(): ActiveAlarm[] {
    return [...this.active].sort((a, b) => PRIORITY_RANK[a.priority] - PRIORITY_RANK[b.priority] || b.since - a.since);
  }

  /** The highest priority active (unacknowledged ones flash). */
  get top(): Priority | null {
    return this.sorted[0]?.priority ?? null;
  }

  get flashing(): boolean {
    return this.active.some((a) => a.priority === "high" && !a.acked);
  }

  /** Bring the active list in line with the conditions that hold; log what changed. */
  update(conds: Condition[], now: number): void {
    const iso = new Date(now).toISOString();
    const byKey = new Map(conds.map((c) => [c.key, c]));
    let changed = false;
    const kept: ActiveAlarm[] = [];
    for (const a of this.active) {
      const c = byKey.get(a.key);
      if (c === undefined || c.priority !== a.priority) {
        const e = this.log.find((x) => x.id === a.logId);
        if (e) e.clearedAt = iso;
        changed = true;
        continue;
      }
      if (c.text !== a.text) a.text = c.text;
      kept.push(a);
      byKey.delete(a.key);
    }
    for (const c of byKey.values()) {
      const id = this.nextId++;
      this.log.unshift({ id, key: c.key, priority: c.priority, text: c.text, raisedAt: iso, clearedAt: null, ackedBy: null, ackedAt: null });
      kept.push({ ...c, since: now, acked: false, logId: id });
      changed = true;
    }
    if (changed) {
      this.active = kept;
      if (this.log.length > LOG_KEEP) this.log.length = LOG_KEEP;
      this.save();
    }
  }

  /** Acknowledge one alarm (or all with key null): its flash stops, it stays listed. */
  ack(key: string | null, by: string): void {
    const iso = new Date().toISOString();
    for (const a of this.active) {
      if ((key === null || a.key === key) && !a.acked) {
        a.acked = true;
        const e = this.log.find((x) => x.id === a.logId);
        if (e) {
          e.ackedBy = by;
          e.ackedAt = iso;
        }
      }
    }
    this.save();
  }

  private save(): void {
    try {
      sessionStorage.setItem(LOG_KEY, JSON.stringify(this.log));
    } catch {
      // storage full or disabled: the log stays in memory
    }
  }
}

export const alarms = new Alarms();
