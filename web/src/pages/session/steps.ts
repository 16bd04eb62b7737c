// The steps of a session in the wizard, and which are done according to the server's state.
import type { Schemas } from "../../lib/api";

export const STEPS = [
  { key: "patient", label: "Patient" },
  { key: "fit", label: "Fit" },
  { key: "don", label: "Don" },
  { key: "protocol", label: "Protocol" },
  { key: "run", label: "Run" },
  { key: "doff", label: "Doff" },
  { key: "export", label: "Export & close" },
] as const;

export type StepKey = (typeof STEPS)[number]["key"];

export function isStep(s: string | undefined): s is StepKey {
  return STEPS.some((x) => x.key === s);
}

/** What the server says about a session: the wizard's state is this, never the browser's. */
export interface SessionState {
  session: Schemas["SessionPublic"];
  checklists: Schemas["ChecklistPublic"][];
  trials: Schemas["TrialPublic"][];
}

export function checklist(st: SessionState, kind: "don" | "doff"): Schemas["ChecklistPublic"] | undefined {
  // the newest of that kind
  return st.checklists.filter((c) => c.kind === kind).sort((a, b) => b.started_at.localeCompare(a.started_at))[0];
}

export function doneSteps(st: SessionState): Record<StepKey, boolean> {
  const closed = st.session.status === "closed";
  const ran = st.trials.some((t) => t.status === "completed");
  return {
    patient: true,
    fit: st.session.readiness.fit_recorded,
    // the don checklist's own record: readiness stops counting it once the doff is done
    don: checklist(st, "don")?.complete === true,
    protocol: st.trials.length > 0,
    run: ran,
    doff: checklist(st, "doff")?.complete === true,
    export: closed,
  };
}

/** The first step not done (where a session opened without a step resumes). */
export function firstOpen(st: SessionState): StepKey {
  const done = doneSteps(st);
  return STEPS.find((s) => !done[s.key])?.key ?? "export";
}

/** "1 min 05 s" from seconds. */
export function clock(s: number): string {
  const t = Math.max(0, Math.floor(s));
  const m = Math.floor(t / 60);
  const sec = String(t % 60).padStart(2, "0");
  return m > 0 ? `${m} min ${sec} s` : `${t % 60} s`;
}
