// Protocol blocks in the editor: the kinds the schema allows, which fields each kind uses (see
// docs/protocols.md and BlockIn in server/schemas/protocol.py), their labels with units, and
// the body sent to the API (only the fields of the block's kind; the rest take the defaults).
import type { Schemas } from "../../lib/api";

export type BlockIn = Schemas["BlockIn"];
export type ProtocolBody = Schemas["ProtocolBody"];
export type Kind = BlockIn["kind"];

/** A block as the form holds it: every field, so that changing the kind keeps what was typed. */
export interface BlockDraft {
  /** A key for the list (not sent). */
  uid: number;
  kind: Kind;
  joints: string[];
  amplitude_nm: number | null;
  amplitude_deg: number | null;
  velocity_deg_s: number | null;
  duration_s: number | null;
  prbs_bits: number | null;
  bit_period_s: number | null;
  periods: number | null;
  f_min_hz: number | null;
  f_max_hz: number | null;
  period_s: number | null;
  phase: "schroeder" | "random";
  hold_s: number | null;
  return_to_start: boolean;
  repetitions: number | null;
  fade_in_s: number | null;
  fade_out_s: number | null;
  rest_after_s: number | null;
  label: string;
}

export type NumberField =
  | "amplitude_nm"
  | "amplitude_deg"
  | "velocity_deg_s"
  | "duration_s"
  | "prbs_bits"
  | "bit_period_s"
  | "periods"
  | "f_min_hz"
  | "f_max_hz"
  | "period_s"
  | "hold_s"
  | "repetitions"
  | "fade_in_s"
  | "fade_out_s"
  | "rest_after_s";

export const KINDS: { kind: Kind; label: string; family: "torque" | "position" | "either" }[] = [
  { kind: "torque_prbs", label: "Torque PRBS", family: "torque" },
  { kind: "torque_multisine", label: "Torque multisine", family: "torque" },
  { kind: "zero_impedance", label: "Zero impedance (free arm)", family: "torque" },
  { kind: "ramp_and_hold", label: "Ramp and hold (stretch)", family: "position" },
  { kind: "cycloid", label: "Cycloid (stretch)", family: "position" },
  { kind: "hold", label: "Hold (position)", family: "position" },
  { kind: "rest", label: "Rest", family: "either" },
];

export function kindLabel(kind: string): string {
  return KINDS.find((k) => k.kind === kind)?.label ?? kind;
}

/** Field labels with the unit the field's name says. */
export const LABELS: Record<NumberField, string> = {
  amplitude_nm: "Amplitude (N m)",
  amplitude_deg: "Amplitude from the start pose (deg)",
  velocity_deg_s: "Ramp velocity (deg/s)",
  duration_s: "Duration (s)",
  prbs_bits: "PRBS register bits",
  bit_period_s: "Bit period (s)",
  periods: "Periods",
  f_min_hz: "Lowest frequency (Hz)",
  f_max_hz: "Highest frequency (Hz)",
  period_s: "Period (s)",
  hold_s: "Hold (s)",
  repetitions: "Repetitions",
  fade_in_s: "Fade in (s)",
  fade_out_s: "Fade out (s)",
  rest_after_s: "Rest after each repetition (s)",
};

export const INTEGER_FIELDS = new Set<NumberField>(["prbs_bits", "periods", "repetitions"]);

const COMMON: NumberField[] = ["repetitions", "rest_after_s"];

/** The number fields a kind uses, in form order. */
export function numberFields(kind: Kind): NumberField[] {
  switch (kind) {
    case "torque_prbs":
      return ["amplitude_nm", "prbs_bits", "bit_period_s", "periods", "fade_in_s", "fade_out_s", ...COMMON];
    case "torque_multisine":
      return ["amplitude_nm", "f_min_hz", "f_max_hz", "period_s", "periods", "fade_in_s", "fade_out_s", ...COMMON];
    case "ramp_and_hold":
      return ["amplitude_deg", "velocity_deg_s", "hold_s", ...COMMON];
    case "cycloid":
      return ["amplitude_deg", "period_s", "hold_s", ...COMMON];
    default:
      return ["duration_s", ...COMMON];
  }
}

export function usesJoints(kind: Kind): boolean {
  return !["zero_impedance", "hold", "rest"].includes(kind);
}
export function usesPhase(kind: Kind): boolean {
  return kind === "torque_multisine";
}
export function usesReturn(kind: Kind): boolean {
  return kind === "ramp_and_hold" || kind === "cycloid";
}

/** Every field name of a kind as the API spells it (for placing errors at their field). */
export function apiFields(kind: Kind): string[] {
  const out: string[] = ["kind", "label", ...numberFields(kind)];
  if (usesJoints(kind)) out.push("joints");
  if (usesPhase(kind)) out.push("phase");
  if (usesReturn(kind)) out.push("return_to_start");
  return out;
}

let nextUid = 1;

export function newBlock(kind: Kind = "torque_prbs"): BlockDraft {
  return {
    uid: nextUid++,
    kind,
    joints: ["q4"],
    amplitude_nm: 2.0,
    amplitude_deg: 20.0,
    velocity_deg_s: 60.0,
    duration_s: 5.0,
    prbs_bits: 10,
    bit_period_s: 0.005,
    periods: 1,
    f_min_hz: 0.2,
    f_max_hz: 20.0,
    period_s: 1.0,
    phase: "schroeder",
    hold_s: 1.0,
    return_to_start: true,
    repetitions: 1,
    fade_in_s: 0.5,
    fade_out_s: 0.5,
    rest_after_s: 2.0,
    label: "",
  };
}

function jointName(j: number | string): string {
  return typeof j === "number" ? `q${j}` : j;
}

/** A stored block into the form's draft. */
export function draftOf(b: BlockIn): BlockDraft {
  const d = newBlock(b.kind);
  return {
    ...d,
    kind: b.kind,
    joints: (b.joints ?? []).map(jointName),
    amplitude_nm: b.amplitude_nm ?? d.amplitude_nm,
    amplitude_deg: b.amplitude_deg ?? d.amplitude_deg,
    velocity_deg_s: b.velocity_deg_s ?? d.velocity_deg_s,
    duration_s: b.duration_s,
    prbs_bits: b.prbs_bits,
    bit_period_s: b.bit_period_s,
    periods: b.periods,
    f_min_hz: b.f_min_hz,
    f_max_hz: b.f_max_hz,
    period_s: b.period_s,
    phase: b.phase,
    hold_s: b.hold_s,
    return_to_start: b.return_to_start,
    repetitions: b.repetitions,
    fade_in_s: b.fade_in_s ?? 0,
    fade_out_s: b.fade_out_s ?? 0,
    rest_after_s: b.rest_after_s ?? 0,
    label: b.label ?? "",
  };
}

/** The block as the API takes it: the kind's fields only. An empty number is sent as null so
 * that the API names the field ("a valid number"), instead of quietly using a default. */
export function bodyOf(d: BlockDraft): BlockIn {
  const out: Record<string, unknown> = { kind: d.kind };
  if (usesJoints(d.kind)) out.joints = [...d.joints];
  for (const f of numberFields(d.kind)) {
    const v = d[f];
    out[f] = v === undefined || (typeof v === "number" && Number.isNaN(v)) ? null : v;
  }
  if (usesPhase(d.kind)) out.phase = d.phase;
  if (usesReturn(d.kind)) out.return_to_start = d.return_to_start;
  if (d.label !== "") out.label = d.label;
  return out as unknown as BlockIn;
}

/** A number for reading: two decimals, or three significant digits below 1 (0.005 stays
 * 0.005); the stored value keeps every digit. */
export function num(v: number | null | undefined): string {
  if (v === null || v === undefined) return "—";
  return String(Math.abs(v) >= 1 ? Number(v.toFixed(2)) : Number(v.toPrecision(3)));
}

/** One line about a block for tables: its joints and main numbers, with units. */
export function summary(b: BlockIn): string {
  const joints = (b.joints ?? []).map(jointName).join(", ");
  const parts: string[] = [];
  switch (b.kind) {
    case "torque_prbs":
      parts.push(`±${num(b.amplitude_nm)} N m`, `${num(b.prbs_bits)} bits`, `bit ${num(b.bit_period_s)} s`, `${num(b.periods)} period(s)`);
      break;
    case "torque_multisine":
      parts.push(`peak ${num(b.amplitude_nm)} N m`, `${num(b.f_min_hz)}–${num(b.f_max_hz)} Hz`, `period ${num(b.period_s)} s`, `${num(b.periods)} period(s)`);
      break;
    case "ramp_and_hold":
      parts.push(`${num(b.amplitude_deg)} deg`, `${num(b.velocity_deg_s)} deg/s`, `hold ${num(b.hold_s)} s`);
      break;
    case "cycloid":
      parts.push(`${num(b.amplitude_deg)} deg`, `period ${num(b.period_s)} s`, `hold ${num(b.hold_s)} s`);
      break;
    default:
      parts.push(`${num(b.duration_s)} s`);
  }
  return (joints ? `${joints}: ` : "") + parts.join(", ");
}

/** A duration in words: "45 s", "3 min 20 s". */
export function durationText(s: number | null | undefined): string {
  if (s === null || s === undefined || !Number.isFinite(s)) return "—";
  if (s < 60) return `${s.toFixed(s < 10 ? 1 : 0)} s`;
  const m = Math.floor(s / 60);
  return `${m} min ${Math.round(s - 60 * m)} s`;
}

/** The joint colours of every protocol plot (distinct also in grey scale by the dash). */
export const JOINT_COLOURS: Record<string, string> = {
  q1: "#0b5cad",
  q2: "#b34700",
  q3: "#17713a",
  q4: "#7a1fa2",
};
