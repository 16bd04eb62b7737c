<script lang="ts">
  // Open a session: pick a patient (searchable), add a note, open it, go to its first step.
  import { api, errorText, fieldErrors, type Schemas } from "../../lib/api";
  import FieldError from "../../lib/ui/FieldError.svelte";
  import { route } from "../../lib/router.svelte";
  import { session } from "../../lib/session.svelte";

  let q = $state("");
  let patients = $state<Schemas["PatientPublic"][]>([]);
  let patientId = $state("");
  let notes = $state("");
  let error = $state<string | null>(null);
  let errors = $state<Record<string, string>>({});
  let busy = $state(false);

  async function load(): Promise<void> {
    const query = q.trim();
    const { data } = await api.GET("/api/v1/patients", { params: { query: { q: query === "" ? undefined : query, limit: 200 } } });
    patients = data?.data ?? [];
    if (!patients.some((p) => p.id === patientId)) patientId = patients[0]?.id ?? "";
  }

  $effect(() => {
    void q;
    const t = setTimeout(() => void load(), 200);
    return () => clearTimeout(t);
  });

  async function open(event: SubmitEvent): Promise<void> {
    event.preventDefault();
    if (patientId === "") {
      error = "Pick a patient first.";
      return;
    }
    busy = true;
    error = null;
    errors = {};
    const { data, error: err } = await api.POST("/api/v1/sessions", { body: { patient_id: patientId, notes } });
    busy = false;
    if (data === undefined) {
      const f = fieldErrors(err);
      errors = f;
      const other = Object.entries(f).filter(([k]) => k !== "notes");
      error = Object.keys(f).length === 0 ? errorText(err)
        : other.length > 0 ? other.map(([k, v]) => `${k}: ${v}`).join("; ")
        : "No session was opened: correct the field marked above.";
      return;
    }
    route.go(`/sessions/${data.id}/patient`);
  }
</script>

<h1>Open a session</h1>
<form class="panel" onsubmit={open}>
  <label for="ns-search">Find the patient (code or diagnosis)</label>
  <input id="ns-search" type="search" bind:value={q} />
  <label for="ns-patient">Patient</label>
  <select id="ns-patient" bind:value={patientId} size={Math.min(8, Math.max(2, patients.length))}>
    {#each patients as p (p.id)}
      <option value={p.id}>{p.code} — born {p.birth_year}, {p.affected_side} side{p.diagnosis ? `, ${p.diagnosis}` : ""}</option>
    {/each}
  </select>
  {#if patients.length === 0}<p>No patient matches. <a href="#/patients">Create one on the patients page</a>.</p>{/if}
  <label for="ns-notes">Notes</label>
  <textarea id="ns-notes" rows="2" bind:value={notes} aria-invalid={errors.notes ? "true" : undefined}
    aria-describedby={errors.notes ? "err-ns-notes hint-ns-notes" : "hint-ns-notes"}></textarea>
  <FieldError id="ns-notes" {errors} field="notes" />
  <p class="hint" id="hint-ns-notes">Up to 4000 characters.</p>
  {#if error}<p role="alert" class="field-error">{error}</p>{/if}
  <p>
    <button class="primary" type="submit" disabled={busy || !session.can("operator")}>Open the session</button>
    <a href="#/sessions">Cancel</a>
    {#if !session.can("operator")}<span class="reason">Needs the operator role.</span>{/if}
  </p>
</form>

<style>
  input, select, textarea { width: 100%; max-width: 40rem; }
  .reason, .hint { color: var(--muted); }
  .hint { font-size: 0.85rem; margin: 0.1rem 0 0; }
</style>
