<script lang="ts">
  // Step 2: the fit. The person types the measurements in mm (and kg, and the support as a
  // fraction) as the API takes them; "Preview" computes the settings without recording them
  // (`POST /fit/preview`), "Record the fit" records them with the session. A refusal (a value
  // the device cannot take) is shown at its field with the server's reason.
  import { api, errorText, fieldErrors, type Schemas } from "../../lib/api";
  import { session } from "../../lib/session.svelte";
  import type { SessionState } from "./steps";

  interface Props {
    st: SessionState;
    reload: () => Promise<void>;
    onnext: () => void;
  }
  let { st, reload, onnext }: Props = $props();

  type Fit = Schemas["FitPublic"];
  const FIELDS = [
    { key: "upper_arm_length_mm", label: "Upper-arm length (mm)", hint: "shoulder centre to elbow axis; device 261-338 mm", step: "1" },
    { key: "forearm_length_mm", label: "Forearm length (mm)", hint: "elbow axis to wrist; device 177-261 mm", step: "1" },
    { key: "upper_arm_circumference_mm", label: "Upper-arm circumference (mm)", hint: "braces cover 50-130 mm", step: "1" },
    { key: "forearm_circumference_mm", label: "Forearm circumference (mm)", hint: "", step: "1" },
    { key: "elbow_axis_offset_mm", label: "Elbow axis offset (mm, optional)", hint: "behind the upper arm's axis; 10-20 mm typical", step: "1" },
    { key: "body_mass_kg", label: "Body mass (kg, optional)", hint: "default: the patient's recorded mass", step: "0.1" },
    { key: "weight_support_fraction", label: "Weight support (fraction 0-1)", hint: "of the arm's weight carried by the linkage", step: "0.05" },
  ] as const;
  type Key = (typeof FIELDS)[number]["key"];

  let values = $state<Record<Key, number | null>>({
    upper_arm_length_mm: null, forearm_length_mm: null, upper_arm_circumference_mm: null,
    forearm_circumference_mm: null, elbow_axis_offset_mm: null, body_mass_kg: null, weight_support_fraction: 0.5,
  });
  let recorded = $state<Fit | null>(null);
  let preview = $state<Fit | null>(null);
  let errors = $state<Record<string, string>>({});
  let refusal = $state<string | null>(null);
  let busy = $state(false);
  let message = $state<string | null>(null);
  const closed = $derived(st.session.status === "closed");

  $effect(() => {
    const sid = st.session.id;
    if (st.session.readiness.fit_recorded) void api.GET("/api/v1/sessions/{session_id}/fit", { params: { path: { session_id: sid } } }).then(({ data }) => {
      if (data === undefined) return;
      recorded = data;
      for (const f of FIELDS) values[f.key] = (data.inputs[f.key] as number | null | undefined) ?? null;
    });
  });

  function body(): Schemas["FitCreate"] {
    const b: Record<string, number> = {};
    for (const f of FIELDS) {
      const v = values[f.key];
      if (v !== null && v !== undefined) b[f.key] = v;
    }
    return b as unknown as Schemas["FitCreate"];
  }

  function refused(err: unknown): void {
    const f = fieldErrors(err);
    errors = f;
    const known = new Set<string>(FIELDS.map((x) => x.key));
    const other = Object.entries(f).filter(([k]) => !known.has(k));
    refusal = Object.keys(f).length === 0 ? errorText(err) : other.length ? other.map(([k, v]) => (k ? `${k}: ${v}` : v)).join("; ") : "The fit was refused: see the fields marked below.";
  }

  async function doPreview(): Promise<void> {
    busy = true;
    errors = {};
    refusal = null;
    message = null;
    const { data, error } = await api.POST("/api/v1/fit/preview", {
      params: { query: { patient_id: st.session.patient_id } },
      body: body(),
    });
    busy = false;
    if (data === undefined) return refused(error);
    preview = data;
  }

  async function record(event: SubmitEvent): Promise<void> {
    event.preventDefault();
    busy = true;
    errors = {};
    refusal = null;
    const { data, error } = await api.POST("/api/v1/sessions/{session_id}/fit", {
      params: { path: { session_id: st.session.id } },
      body: body(),
    });
    busy = false;
    if (data === undefined) return refused(error);
    recorded = data;
    preview = null;
    message = "The fit is recorded.";
    await reload();
  }

  const shown = $derived(preview ?? recorded);
</script>

<div class="cols">
  <form class="panel" onsubmit={record} novalidate aria-labelledby="fit-h">
    <h2 id="fit-h">Measurements</h2>
    {#each FIELDS as f (f.key)}
      <label for={`fit-${f.key}`}>{f.label}</label>
      <input id={`fit-${f.key}`} type="number" step={f.step} bind:value={values[f.key]}
        aria-invalid={errors[f.key] ? "true" : undefined} aria-describedby={`hint-${f.key} err-fit-${f.key}`} />
      {#if f.hint}<p id={`hint-${f.key}`} class="hint">{f.hint}</p>{/if}
      {#if errors[f.key]}<p id={`err-fit-${f.key}`} class="field-error">{errors[f.key]}</p>{/if}
    {/each}
    {#if refusal}<p role="alert" class="field-error refusal">{refusal}</p>{/if}
    {#if message}<p role="status" class="ok">{message}</p>{/if}
    <p class="actions">
      <button type="button" onclick={doPreview} disabled={busy || !session.can("operator")}>Preview the settings</button>
      <button class="primary" type="submit" disabled={busy || closed || !session.can("operator")}>Record the fit</button>
      {#if !session.can("operator")}<span class="reason">Needs the operator role.</span>{/if}
    </p>
    <p><button type="button" onclick={onnext} disabled={!st.session.readiness.fit_recorded}>Next: don checklist</button></p>
  </form>

  <section class="panel" aria-labelledby="settings-h">
    <h2 id="settings-h">Settings {preview ? "(preview, not recorded)" : recorded ? "(recorded)" : ""}</h2>
    {#if shown}
      {@const s = shown.settings}
      {#if recorded && !preview}<p class="hint">Recorded {new Date(recorded.created_at ?? "").toLocaleString()}.</p>{/if}
      <table>
        <tbody>
          <tr><th scope="row">Upper-arm length setting</th><td>{s.upper_arm_setting_mm} mm</td></tr>
          <tr><th scope="row">Forearm length setting</th><td>{s.forearm_setting_mm} mm</td></tr>
          <tr><th scope="row">Upper-arm brace</th><td>{s.upper_arm_brace_mm} mm</td></tr>
          <tr><th scope="row">Forearm brace</th><td>{s.forearm_brace_mm} mm</td></tr>
          <tr><th scope="row">Support spring r1</th><td>{s.support.spring_r1_mm.toFixed(1)} mm (range {s.support.r1_range_mm.join("–")} mm)</td></tr>
          <tr><th scope="row">Support force</th><td>{s.support.force_n.toFixed(1)} N ({(s.support.weight_support_fraction * 100).toFixed(0)} % of the arm, {s.support.arm_mass_kg.toFixed(2)} kg)</td></tr>
          <tr><th scope="row">Elbow misalignment</th><td>{s.elbow.misalignment_mm.toFixed(1)} mm (margin {s.elbow.margin_mm.toFixed(1)} mm{s.elbow.measured ? "" : ", offset assumed"})</td></tr>
        </tbody>
      </table>
      <h3>Joint limits (ROM {s.rom_source}, margin {s.rom_margin_deg}°)</h3>
      <table>
        <thead><tr><th scope="col">Joint</th><th scope="col">Min (deg)</th><th scope="col">Max (deg)</th></tr></thead>
        <tbody>
          {#each s.joint_limits as j (j.joint)}
            <tr><th scope="row">{j.label} ({j.joint})</th><td>{j.min_deg.toFixed(1)}</td><td>{j.max_deg.toFixed(1)}</td></tr>
          {/each}
        </tbody>
      </table>
    {:else}
      <p>Type the measurements and preview or record the fit.</p>
    {/if}
  </section>
</div>

<style>
  .cols { display: grid; grid-template-columns: minmax(16rem, 24rem) 1fr; gap: 1rem; align-items: start; }
  @media (max-width: 900px) { .cols { grid-template-columns: 1fr; } }
  input { width: 100%; }
  .hint { color: var(--muted); font-size: 0.85rem; margin: 0.1rem 0 0; }
  .actions { display: flex; gap: 0.5rem; flex-wrap: wrap; align-items: center; }
  .ok { background: #e6f3ea; border-left: 4px solid var(--ok); padding: 0.3rem 0.5rem; }
  .refusal { font-weight: 600; }
  .reason { color: var(--muted); }
  h3 { font-size: 1rem; margin: 1rem 0 0.3rem; }
</style>
