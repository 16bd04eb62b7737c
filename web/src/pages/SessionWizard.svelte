<script lang="ts">
  // Sessions: `#/sessions` lists them, `#/sessions/new` opens one, `#/sessions/<id>/<step>` is
  // one step of the wizard per page. The step is in the URL and everything else is read from the
  // server (the session, its checklists and trials), so a reload lands on the same step with the
  // same state. A session opened without a step resumes at the first step not done.
  import { api, errorText } from "../lib/api";
  import { route } from "../lib/router.svelte";
  import Stepper from "./session/Stepper.svelte";
  import SessionList from "./session/SessionList.svelte";
  import NewSession from "./session/NewSession.svelte";
  import PatientStep from "./session/PatientStep.svelte";
  import FitStep from "./session/FitStep.svelte";
  import ChecklistStep from "./session/ChecklistStep.svelte";
  import ProtocolStep from "./session/ProtocolStep.svelte";
  import RunStep from "./session/RunStep.svelte";
  import ExportStep from "./session/ExportStep.svelte";
  import { doneSteps, firstOpen, isStep, STEPS, type SessionState } from "./session/steps";

  const id = $derived(route.parts[1]);
  const stepPart = $derived(route.parts[2]);

  let st = $state<SessionState | null>(null);
  let error = $state<string | null>(null);
  let loadedId: string | null = null;

  async function reload(): Promise<void> {
    const sid = id;
    if (sid === undefined || sid === "new") return;
    const [s, c, t] = await Promise.all([
      api.GET("/api/v1/sessions/{session_id}", { params: { path: { session_id: sid } } }),
      api.GET("/api/v1/sessions/{session_id}/checklists", { params: { path: { session_id: sid } } }),
      api.GET("/api/v1/sessions/{session_id}/trials", { params: { path: { session_id: sid } } }),
    ]);
    if (sid !== id) return; // the user moved on meanwhile
    if (s.data === undefined) {
      error = `Session ${sid}: ${errorText(s.error)}`;
      st = null;
      return;
    }
    error = null;
    st = { session: s.data, checklists: c.data?.data ?? [], trials: t.data?.data ?? [] };
  }

  $effect(() => {
    const sid = id;
    if (sid !== undefined && sid !== "new" && sid !== loadedId) {
      loadedId = sid;
      st = null;
      void reload();
    }
  });

  // No step (or an unknown one) in the URL: resume where the server's state says.
  $effect(() => {
    if (st !== null && st.session.id === id && !isStep(stepPart)) {
      route.go(`/sessions/${id}/${firstOpen(st)}`);
    }
  });

  const step = $derived(isStep(stepPart) ? stepPart : null);
  const done = $derived(st ? doneSteps(st) : null);
  const stepLabel = $derived(STEPS.find((s) => s.key === step)?.label ?? "");

  function go(next: string): void {
    route.go(`/sessions/${id}/${next}`);
  }
</script>

{#if id === undefined}
  <SessionList />
{:else if id === "new"}
  <NewSession />
{:else if error}
  <h1>Session</h1>
  <p role="alert" class="field-error">{error}</p>
  <p><a href="#/sessions">Back to the sessions</a></p>
{:else if st === null || done === null}
  <h1>Session</h1>
  <p>Loading the session…</p>
{:else}
  <header class="head">
    <h1>Session of {st.session.patient_code} <span class="sub">— {stepLabel}</span></h1>
    <p class="meta">
      {st.session.status === "closed" ? "Closed" : "Open"} · operator {st.session.operator_username} ·
      station {st.session.station} · state: {st.session.state}
      · <a href="#/sessions">all sessions</a>
    </p>
  </header>
  {#if step}<Stepper sessionId={st.session.id} current={step} {done} />{/if}
  {#if step === "patient"}
    <PatientStep st={st} onnext={() => go("fit")} />
  {:else if step === "fit"}
    <FitStep st={st} {reload} onnext={() => go("don")} />
  {:else if step === "don"}
    <ChecklistStep st={st} {reload} kind="don" onnext={() => go("protocol")} />
  {:else if step === "protocol"}
    <ProtocolStep st={st} onnext={(pid) => route.go(`/sessions/${id}/run?protocol=${pid}`)} />
  {:else if step === "run"}
    <RunStep st={st} {reload} onnext={() => go("doff")} />
  {:else if step === "doff"}
    <ChecklistStep st={st} {reload} kind="doff" onnext={() => go("export")} />
  {:else if step === "export"}
    <ExportStep st={st} {reload} />
  {/if}
{/if}

<style>
  .head h1 { margin-bottom: 0.2rem; }
  .sub { font-weight: 400; color: var(--muted); }
  .meta { margin-top: 0; color: var(--muted); }
</style>
