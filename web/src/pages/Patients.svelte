<script lang="ts">
  // Patients: list and search (the API's `q`: code or diagnosis), create, edit and delete.
  // One request per save, so nothing is stored half-way; the API's 422 field errors are shown
  // at the fields. Units as the API takes them: body mass in kg, height in m, ROM in degrees.
  // Creating, editing and deleting need the clinician role (the buttons say so for others).
  import { api, errorText, fieldErrors, type Schemas } from "../lib/api";
  import { session } from "../lib/session.svelte";
  import FieldError from "../lib/ui/FieldError.svelte";

  type Patient = Schemas["PatientPublic"];
  const JOINTS = ["Shoulder abduction (q1)", "Shoulder flexion (q2)", "Shoulder rotation (q3)", "Elbow flexion (q4)"];
  const SEXES = ["female", "male", "other", "unknown"] as const;
  const SIDES = ["left", "right", "both", "none"] as const;
  const ASHWORTH = ["0", "1", "1+", "2", "3", "4"] as const;

  interface Form {
    code: string;
    birth_year: number | null;
    sex: (typeof SEXES)[number];
    body_mass_kg: number | null;
    height_m: number | null;
    affected_side: (typeof SIDES)[number];
    diagnosis: string;
    diagnosis_date: string;
    fugl_meyer_ue: number | null;
    modified_ashworth: "" | (typeof ASHWORTH)[number];
    rom: { min: number | null; max: number | null }[];
    notes: string;
  }

  function blank(): Form {
    return {
      code: "", birth_year: null, sex: "unknown", body_mass_kg: null, height_m: null,
      affected_side: "left", diagnosis: "", diagnosis_date: "", fugl_meyer_ue: null,
      modified_ashworth: "", rom: JOINTS.map(() => ({ min: null, max: null })), notes: "",
    };
  }

  function fromPatient(p: Patient): Form {
    return {
      code: p.code, birth_year: p.birth_year, sex: p.sex, body_mass_kg: p.body_mass_kg,
      height_m: p.height_m, affected_side: p.affected_side, diagnosis: p.diagnosis ?? "",
      diagnosis_date: p.diagnosis_date ?? "", fugl_meyer_ue: p.fugl_meyer_ue,
      modified_ashworth: p.modified_ashworth ?? "",
      rom: JOINTS.map((_, i) => ({ min: p.passive_rom_deg?.[i]?.min_deg ?? null, max: p.passive_rom_deg?.[i]?.max_deg ?? null })),
      notes: p.notes,
    };
  }

  let patients = $state<Patient[]>([]);
  let count = $state(0);
  let q = $state("");
  let listError = $state<string | null>(null);
  let loading = $state(false);

  /** null: no form open; "new": creating; else the id of the patient being edited. */
  let editing = $state<string | null>(null);
  let form = $state<Form>(blank());
  let errors = $state<Record<string, string>>({});
  let formError = $state<string | null>(null);
  let saving = $state(false);
  let message = $state<string | null>(null);
  let confirmDelete = $state<Patient | null>(null);

  const canEdit = $derived(session.can("clinician"));
  const reason = "Needs the clinician role";

  async function load(): Promise<void> {
    loading = true;
    const query = q.trim();
    const { data, error } = await api.GET("/api/v1/patients", {
      params: { query: { q: query === "" ? undefined : query, limit: 200 } },
    });
    loading = false;
    if (data === undefined) {
      listError = errorText(error);
      return;
    }
    listError = null;
    patients = data.data;
    count = data.count;
  }

  let searchTimer: ReturnType<typeof setTimeout> | undefined;
  function onSearch(): void {
    clearTimeout(searchTimer);
    searchTimer = setTimeout(() => void load(), 250);
  }

  $effect(() => {
    void load();
    return () => clearTimeout(searchTimer);
  });

  function openNew(): void {
    editing = "new";
    form = blank();
    errors = {};
    formError = null;
    message = null;
  }

  function openEdit(p: Patient): void {
    editing = p.id;
    form = fromPatient(p);
    errors = {};
    formError = null;
    message = null;
  }

  /** The form as the API's body; ROM only when all eight values are typed (else none). */
  function body(): Record<string, unknown> {
    const romTyped = form.rom.some((r) => r.min !== null || r.max !== null);
    return {
      code: form.code.trim(),
      birth_year: form.birth_year,
      sex: form.sex,
      body_mass_kg: form.body_mass_kg,
      height_m: form.height_m,
      affected_side: form.affected_side,
      diagnosis: form.diagnosis.trim() === "" ? null : form.diagnosis.trim(),
      diagnosis_date: form.diagnosis_date === "" ? null : form.diagnosis_date,
      fugl_meyer_ue: form.fugl_meyer_ue,
      modified_ashworth: form.modified_ashworth === "" ? null : form.modified_ashworth,
      passive_rom_deg: romTyped ? form.rom.map((r) => ({ min_deg: r.min, max_deg: r.max })) : null,
      notes: form.notes,
    };
  }

  async function save(event: SubmitEvent): Promise<void> {
    event.preventDefault();
    saving = true;
    errors = {};
    formError = null;
    const b = body();
    const res =
      editing === "new"
        ? await api.POST("/api/v1/patients", { body: b as Schemas["PatientCreate"] })
        : await api.PATCH("/api/v1/patients/{patient_id}", {
            params: { path: { patient_id: editing ?? "" } },
            body: b as Schemas["PatientUpdate"],
          });
    saving = false;
    if (res.data === undefined) {
      const fields = fieldErrors(res.error);
      const known = new Set(["code", "birth_year", "sex", "body_mass_kg", "height_m", "affected_side", "diagnosis",
        "diagnosis_date", "fugl_meyer_ue", "modified_ashworth", "notes", "passive_rom_deg"]);
      const romKeys = /^passive_rom_deg(\.\d+(\.(min_deg|max_deg))?)?$/;
      errors = fields;
      const other = Object.entries(fields).filter(([k]) => !known.has(k) && !romKeys.test(k));
      if (Object.keys(fields).length === 0) formError = errorText(res.error);
      else if (other.length > 0) formError = other.map(([k, v]) => `${k}: ${v}`).join("; ");
      else formError = "Nothing was saved: correct the fields marked below.";
      return;
    }
    message = editing === "new" ? `Patient ${res.data.code} created.` : `Patient ${res.data.code} saved.`;
    editing = null;
    await load();
  }

  async function remove(p: Patient): Promise<void> {
    const { error, response } = await api.DELETE("/api/v1/patients/{patient_id}", {
      params: { path: { patient_id: p.id }, query: { reason: "deleted in the console" } },
    });
    confirmDelete = null;
    if (!response.ok) {
      message = `Patient ${p.code} was not deleted: ${errorText(error)}`;
      return;
    }
    message = `Patient ${p.code} deleted.`;
    if (editing === p.id) editing = null;
    await load();
  }

  function romErr(i: number, k: "min_deg" | "max_deg"): string | undefined {
    return errors[`passive_rom_deg.${i}.${k}`] ?? (k === "max_deg" ? errors[`passive_rom_deg.${i}`] : undefined);
  }
</script>

<h1>Patients</h1>

<div class="toolbar">
  <div>
    <label for="patient-search">Search (code or diagnosis)</label>
    <input id="patient-search" type="search" bind:value={q} oninput={onSearch} placeholder="e.g. LMP-00 or stroke" />
  </div>
  <div class="new">
    <button class="primary" type="button" onclick={openNew} disabled={!canEdit} aria-describedby={canEdit ? undefined : "role-reason"}>New patient</button>
    {#if !canEdit}<span id="role-reason" class="reason">{reason} to create or edit patients.</span>{/if}
  </div>
</div>

{#if message}<p role="status" class="message">{message}</p>{/if}
{#if listError}<p role="alert" class="field-error">{listError}</p>{/if}

{#if editing !== null}
  <form class="panel" onsubmit={save} novalidate aria-labelledby="form-title">
    <h2 id="form-title">{editing === "new" ? "New patient" : `Edit patient ${form.code}`}</h2>
    {#if formError}<p role="alert" class="field-error form-error">{formError}</p>{/if}
    <div class="grid">
      <div>
        <label for="p-code">Code (pseudonym)</label>
        <input id="p-code" bind:value={form.code} aria-invalid={errors.code ? "true" : undefined} aria-describedby="err-p-code" />
        <FieldError id="p-code" {errors} field="code" />
      </div>
      <div>
        <label for="p-birth-year">Birth year</label>
        <input id="p-birth-year" type="number" step="1" bind:value={form.birth_year} aria-invalid={errors.birth_year ? "true" : undefined} aria-describedby="err-p-birth-year" />
        <FieldError id="p-birth-year" {errors} field="birth_year" />
      </div>
      <div>
        <label for="p-sex">Sex</label>
        <select id="p-sex" bind:value={form.sex}>{#each SEXES as s (s)}<option value={s}>{s}</option>{/each}</select>
        <FieldError id="p-sex" {errors} field="sex" />
      </div>
      <div>
        <label for="p-mass">Body mass (kg)</label>
        <input id="p-mass" type="number" step="0.1" bind:value={form.body_mass_kg} aria-invalid={errors.body_mass_kg ? "true" : undefined} aria-describedby="err-p-mass" />
        <FieldError id="p-mass" {errors} field="body_mass_kg" />
      </div>
      <div>
        <label for="p-height">Height (m)</label>
        <input id="p-height" type="number" step="0.01" bind:value={form.height_m} aria-invalid={errors.height_m ? "true" : undefined} aria-describedby="err-p-height" />
        <FieldError id="p-height" {errors} field="height_m" />
      </div>
      <div>
        <label for="p-side">Affected side</label>
        <select id="p-side" bind:value={form.affected_side}>{#each SIDES as s (s)}<option value={s}>{s}</option>{/each}</select>
        <FieldError id="p-side" {errors} field="affected_side" />
      </div>
      <div class="wide">
        <label for="p-diagnosis">Diagnosis</label>
        <input id="p-diagnosis" bind:value={form.diagnosis} aria-invalid={errors.diagnosis ? "true" : undefined} aria-describedby="err-p-diagnosis" />
        <FieldError id="p-diagnosis" {errors} field="diagnosis" />
      </div>
      <div>
        <label for="p-ddate">Diagnosis date</label>
        <input id="p-ddate" type="date" bind:value={form.diagnosis_date} aria-invalid={errors.diagnosis_date ? "true" : undefined} aria-describedby="err-p-ddate" />
        <FieldError id="p-ddate" {errors} field="diagnosis_date" />
      </div>
      <div>
        <label for="p-fm">Fugl-Meyer UE (0-66)</label>
        <input id="p-fm" type="number" step="1" bind:value={form.fugl_meyer_ue} aria-invalid={errors.fugl_meyer_ue ? "true" : undefined} aria-describedby="err-p-fm" />
        <FieldError id="p-fm" {errors} field="fugl_meyer_ue" />
      </div>
      <div>
        <label for="p-mas">Modified Ashworth</label>
        <select id="p-mas" bind:value={form.modified_ashworth}>
          <option value="">not assessed</option>
          {#each ASHWORTH as s (s)}<option value={s}>{s}</option>{/each}
        </select>
        <FieldError id="p-mas" {errors} field="modified_ashworth" />
      </div>
    </div>
    <fieldset>
      <legend>Passive range of motion (deg; leave all empty if not measured)</legend>
      <FieldError id="p-rom" {errors} field="passive_rom_deg" />
      <table>
        <thead><tr><th scope="col">Joint</th><th scope="col">Min (deg)</th><th scope="col">Max (deg)</th></tr></thead>
        <tbody>
          {#each JOINTS as j, i (j)}
            <tr>
              <th scope="row">{j}</th>
              <td>
                <label class="visually-hidden" for={`rom-min-${i}`}>{j} min (deg)</label>
                <input id={`rom-min-${i}`} type="number" step="1" bind:value={form.rom[i].min} aria-invalid={romErr(i, "min_deg") ? "true" : undefined} />
                {#if romErr(i, "min_deg")}<p class="field-error">{romErr(i, "min_deg")}</p>{/if}
              </td>
              <td>
                <label class="visually-hidden" for={`rom-max-${i}`}>{j} max (deg)</label>
                <input id={`rom-max-${i}`} type="number" step="1" bind:value={form.rom[i].max} aria-invalid={romErr(i, "max_deg") ? "true" : undefined} />
                {#if romErr(i, "max_deg")}<p class="field-error">{romErr(i, "max_deg")}</p>{/if}
              </td>
            </tr>
          {/each}
        </tbody>
      </table>
    </fieldset>
    <label for="p-notes">Notes</label>
    <textarea id="p-notes" rows="2" bind:value={form.notes}></textarea>
    <FieldError id="p-notes" {errors} field="notes" />
    <p class="actions">
      <button class="primary" type="submit" disabled={saving || !canEdit}>{editing === "new" ? "Create patient" : "Save changes"}</button>
      <button type="button" onclick={() => (editing = null)}>Cancel</button>
    </p>
  </form>
{/if}

{#if confirmDelete}
  <div class="panel confirm" role="alertdialog" aria-labelledby="confirm-title">
    <p id="confirm-title"><strong>Delete patient {confirmDelete.code}?</strong> This cannot be undone (a patient with sessions cannot be deleted).</p>
    <button type="button" class="danger" onclick={() => confirmDelete && remove(confirmDelete)}>Delete {confirmDelete.code}</button>
    <button type="button" onclick={() => (confirmDelete = null)}>Keep</button>
  </div>
{/if}

<p class="count" aria-live="polite">{loading ? "Loading…" : `${count} patient${count === 1 ? "" : "s"}${q.trim() ? ` match “${q.trim()}”` : ""}`}</p>
<table class="list">
  <thead>
    <tr><th scope="col">Code</th><th scope="col">Born</th><th scope="col">Sex</th><th scope="col">Mass (kg)</th><th scope="col">Height (m)</th><th scope="col">Side</th><th scope="col">Diagnosis</th><th scope="col"><span class="visually-hidden">Actions</span></th></tr>
  </thead>
  <tbody>
    {#each patients as p (p.id)}
      <tr>
        <td>{p.code}</td><td>{p.birth_year}</td><td>{p.sex}</td><td>{p.body_mass_kg}</td><td>{p.height_m.toFixed(2)}</td>
        <td>{p.affected_side}</td><td>{p.diagnosis ?? "—"}</td>
        <td class="row-actions">
          <button type="button" onclick={() => openEdit(p)} disabled={!canEdit} title={canEdit ? undefined : reason} aria-label={`Edit ${p.code}`}>Edit</button>
          <button type="button" onclick={() => (confirmDelete = p)} disabled={!canEdit} title={canEdit ? undefined : reason} aria-label={`Delete ${p.code}`}>Delete</button>
        </td>
      </tr>
    {:else}
      <tr><td colspan="8">No patients{q.trim() ? " match the search" : " yet"}.</td></tr>
    {/each}
  </tbody>
</table>

<style>
  .toolbar { display: flex; gap: 1.5rem; align-items: end; flex-wrap: wrap; margin-bottom: 1rem; }
  .toolbar input { width: 18rem; }
  .new { display: flex; gap: 0.6rem; align-items: center; }
  .reason { color: var(--muted); font-size: 0.9rem; }
  .grid { display: grid; grid-template-columns: repeat(auto-fill, minmax(12rem, 1fr)); gap: 0 1rem; }
  .grid .wide { grid-column: span 2; }
  .grid input, .grid select { width: 100%; }
  fieldset { margin: 1rem 0 0; border: 1px solid var(--line); border-radius: 4px; }
  fieldset input { width: 7rem; }
  textarea { width: 100%; }
  .actions { display: flex; gap: 0.6rem; }
  .message { background: #e6f3ea; border-left: 4px solid var(--ok); padding: 0.4rem 0.6rem; }
  .form-error { font-weight: 600; }
  .confirm { border-color: var(--alarm-high); }
  .danger { background: var(--alarm-high); color: #fff; border-color: var(--alarm-high); }
  .row-actions { white-space: nowrap; }
  .count { color: var(--muted); }
</style>
