// The reference angle of a position protocol, worked out from its blocks (deg, from the start
// pose), for the dry-run plot: the dry-run answer has the predicted peaks, not the samples.
// It follows docs/protocols.md: ramp_and_hold ramps by amplitude_deg at velocity_deg_s, holds
// hold_s and (return_to_start) ramps back; cycloid does the same with a cycloidal ramp of
// period_s; hold and rest keep the angle for duration_s; every block repeats `repetitions`
// times with rest_after_s after each. Torque blocks have no angle reference (null).
import type { Schemas } from "../../lib/api";

type Block = Schemas["BlockIn"];

/** 0-based joint index of "q1".."q4" or 1..4; null when not a joint. */
export function jointIndex(j: string | number): number | null {
  const n = typeof j === "number" ? j : Number(String(j).replace(/^q/i, ""));
  return Number.isInteger(n) && n >= 1 && n <= 4 ? n - 1 : null;
}

/** The joints a protocol moves (0-based, sorted). */
export function movedJoints(blocks: Block[]): number[] {
  const set = new Set<number>();
  for (const b of blocks) for (const j of b.joints ?? []) {
    const i = jointIndex(j);
    if (i !== null) set.add(i);
  }
  return [...set].sort();
}

/** Time (s) and angle (deg) of joint `joint` sampled every `dt` s; null for a torque protocol. */
export function referenceDeg(body: Schemas["ProtocolBody"], joint: number, dt = 0.02): { t: number[]; q: number[] } | null {
  const t: number[] = [];
  const q: number[] = [];
  const start = body.start_pose_deg?.[joint] ?? 0;
  let now = 0;
  let angle = start;
  const push = (duration: number, f: (s: number) => number): void => {
    const n = Math.max(1, Math.ceil(duration / dt));
    for (let i = 0; i < n; i++) {
      const s = (i * duration) / n;
      t.push(now + s);
      q.push(f(s));
    }
    now += duration;
    angle = f(duration);
  };
  for (const b of body.blocks) {
    const moves = (b.joints ?? []).some((j) => jointIndex(j) === joint);
    const reps = Math.max(1, b.repetitions ?? 1);
    for (let r = 0; r < reps; r++) {
      if (b.kind === "ramp_and_hold" || b.kind === "cycloid") {
        const amp = moves ? (b.amplitude_deg ?? 0) : 0;
        const base = angle;
        const ramp = b.kind === "ramp_and_hold"
          ? Math.abs(b.amplitude_deg ?? 0) / Math.max(Math.abs(b.velocity_deg_s ?? 1), 1e-6)
          : (b.period_s ?? 1);
        const shape = b.kind === "ramp_and_hold"
          ? (s: number) => s / ramp
          : (s: number) => s / ramp - Math.sin((2 * Math.PI * s) / ramp) / (2 * Math.PI);
        push(ramp, (s) => base + amp * shape(s));
        push(b.hold_s ?? 1, () => base + amp);
        if (b.return_to_start ?? true) push(ramp, (s) => base + amp * (1 - shape(s)));
      } else if (b.kind === "hold" || b.kind === "rest") {
        const a = angle;
        push(b.duration_s ?? 0, () => a);
      } else {
        return null;
      }
      const a = angle;
      if ((b.rest_after_s ?? 0) > 0) push(b.rest_after_s ?? 0, () => a);
    }
  }
  t.push(now);
  q.push(angle);
  return { t, q };
}
