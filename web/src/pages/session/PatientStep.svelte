<script lang="ts">
  // Step 1: who the session is for (the patient's record, read-only here).
  import { api, type Schemas } from "../../lib/api";
  import type { SessionState } from "./steps";

  interface Props {
    st: SessionState;
    onnext: () => void;
  }
  let { st, onnext }: Props = $props();
  let patient = $state<Schemas["PatientPublic"] | null>(null);

  $effect(() => {
    const pid = st.session.patient_id;
    void api.GET("/api/v1/patients/{patient_id}", { params: { path: { patient_id: pid } } }).then(({ data }) => {
      patient = data ?? null;
    });
  });
</script>

<section class="panel" aria-labelledby="patient-h">
  <h2 id="patient-h">Patient</h2>
  {#if patient}
    <dl class="facts">
      <dt>Code</dt><dd>{patient.code}</dd>
      <dt>Born</dt><dd>{patient.birth_year}</dd>
      <dt>Sex</dt><dd>{patient.sex}</dd>
      <dt>Body mass</dt><dd>{patient.body_mass_kg} kg</dd>
      <dt>Height</dt><dd>{patient.height_m.toFixed(2)} m</dd>
      <dt>Affected side</dt><dd>{patient.affected_side}</dd>
      <dt>Diagnosis</dt><dd>{patient.diagnosis ?? "—"}</dd>
      <dt>Passive ROM</dt>
      <dd>{patient.passive_rom_deg ? patient.passive_rom_deg.map((r, i) => `q${i + 1} ${r.min_deg}…${r.max_deg}°`).join(", ") : "not measured (the device's range is used)"}</dd>
    </dl>
  {:else}
    <p>Loading the patient…</p>
  {/if}
  {#if st.session.notes}<p><strong>Session notes:</strong> {st.session.notes}</p>{/if}
  <p><button class="primary" type="button" onclick={onnext}>Next: fit</button></p>
</section>

<style>
  .facts { display: grid; grid-template-columns: 10rem 1fr; gap: 0.2rem 1rem; }
  dt { font-weight: 600; }
  dd { margin: 0; }
</style>
