<script lang="ts">
  // The audit trail (clinician and admin): GET /audit with its filters, newest first, a page at
  // a time; and "Verify the chain" (GET /audit/verify): rows checked, every bad row with its
  // reason, the anchors checked and any warning.
  import { onDestroy } from "svelte";
  import { api, errorText, fieldErrors, type Schemas } from "../lib/api";
  import FieldError from "../lib/ui/FieldError.svelte";
  import { session } from "../lib/session.svelte";

  const PAGE = 50;
  const ACTIONS = [
    "auth.", "checklist.", "fit.", "patient.", "protocol.", "session.", "trial.", "user.",
    "auth.login", "auth.login_failed", "checklist.override", "patient.create", "patient.update",
    "protocol.create", "protocol.new_version", "session.close", "trial.start", "trial.abort",
    "trial.refused", "user.create", "user.update",
  ];
  const TARGETS = ["archive", "checklist", "controller", "patient", "protocol", "session", "trial", "user"];

  let action = $state("");
  let username = $state("");
  let targetType = $state("");
  let targetId = $state("");
  let since = $state("");
  let until = $state("");

  let rows = $state<Schemas["AuditEntryPublic"][]>([]);
  let count = $state(0);
  let skip = $state(0);
  let loading = $state(false);
  let errors = $state<Record<string, string>>({});
  let error = $state<string | null>(null);

  let verifying = $state(false);
  let elapsed = $state(0);
  let verify = $state<Schemas["AuditVerifyPublic"] | null>(null);
  let verifyError = $state<string | null>(null);
  let timer: ReturnType<typeof setInterval> | undefined;

  /** A datetime-local value read as UTC (the API's filters are UTC). */
  const utc = (v: string): string | undefined => (v === "" ? undefined : `${v.length === 16 ? `${v}:00` : v}Z`);

  async function load(): Promise<void> {
    loading = true;
    const query = {
      action: action.trim() || undefined,
      username: username.trim() || undefined,
      target_type: targetType.trim() || undefined,
      target_id: targetId.trim() || undefined,
      since: utc(since),
      until: utc(until),
      skip,
      limit: PAGE,
    };
    const { data, error: e, response } = await api.GET("/api/v1/audit", { params: { query } });
    loading = false;
    if (data === undefined) {
      rows = [];
      count = 0;
      errors = response.status === 422 ? fieldErrors(e) : {};
      error = response.status === 422 ? "A filter is not valid: see the field." : errorText(e);
      return;
    }
    errors = {};
    error = null;
    rows = data.data;
    count = data.count;
  }

  $effect(() => {
    if (session.can("clinician")) void load();
  });

  function apply(event: SubmitEvent): void {
    event.preventDefault();
    skip = 0;
    void load();
  }
  function clear(): void {
    action = username = targetType = targetId = since = until = "";
    skip = 0;
    void load();
  }
  function page(by: number): void {
    skip = Math.max(0, skip + by * PAGE);
    void load();
  }

  async function runVerify(): Promise<void> {
    verifying = true;
    verify = null;
    verifyError = null;
    elapsed = 0;
    const t0 = performance.now();
    timer = setInterval(() => (elapsed = (performance.now() - t0) / 1000), 250);
    const { data, error: e } = await api.GET("/api/v1/audit/verify");
    clearInterval(timer);
    elapsed = (performance.now() - t0) / 1000;
    verifying = false;
    if (data === undefined) verifyError = errorText(e);
    else verify = data;
  }
  onDestroy(() => clearInterval(timer));

  const err = (k: string): string | undefined => errors[`query.${k}`];
  /** The input's description: its error (when there is one) and its hint. */
  const described = (id: string, k: string, hint = true): string | undefined =>
    [err(k) ? `err-${id}` : "", hint ? `hint-${id}` : ""].filter((x) => x !== "").join(" ") || undefined;
  const FILTER_HINT = "up to 64 letters, digits and _ . : -";
  const json = (v: unknown): string => JSON.stringify(v, null, 1);
</script>

<h1>Audit log</h1>
{#if !session.can("clinician")}
  <p role="alert">Clinicians and admins only: your role ({session.user?.role}) cannot read the audit log.</p>
{:else}
  <section class="panel">
    <h2>Verify the chain</h2>
    <p class="hint">Walks every row's hash from the first, and checks the head against the anchors kept outside the database.</p>
    <button type="button" class="primary" onclick={runVerify} disabled={verifying}>Verify the chain</button>
    <div aria-live="polite" class="verify">
      {#if verifying}
        <p role="status">Verifying the chain… {elapsed.toFixed(1)} s</p>
      {:else if verifyError}
        <p class="field-error" role="alert">The verification could not run: {verifyError}</p>
      {:else if verify}
        <p role="status" class={verify.ok ? "good" : "bad"}>
          {verify.ok ? "✔ The chain verifies" : "✘ The chain does NOT verify"}: {verify.rows} rows checked,
          {verify.problems.length} bad row{verify.problems.length === 1 ? "" : "s"}, {verify.anchors} anchor{verify.anchors === 1 ? "" : "s"} checked
          (head row {verify.head_seq}, {elapsed.toFixed(1)} s).
        </p>
        <p class="hint">Head hash <code>{verify.head_hash}</code></p>
        {#each verify.warnings as w (w)}<p class="warn">Warning: {w}</p>{/each}
        {#if verify.problems.length > 0}
          <table>
            <caption>Bad rows</caption>
            <thead><tr><th scope="col">Row</th><th scope="col">Problem</th><th scope="col">Reason</th></tr></thead>
            <tbody>
              {#each verify.problems as p, i (i)}<tr><td>{p.seq}</td><td>{p.kind}</td><td>{p.message}</td></tr>{/each}
            </tbody>
          </table>
        {/if}
      {/if}
    </div>
  </section>

  <form class="filters panel" aria-label="Filters" onsubmit={apply} novalidate>
    <div>
      <label for="a-action">Action (or a prefix ending in “.”)</label>
      <input id="a-action" list="a-actions" bind:value={action} aria-invalid={err("action") ? "true" : undefined} aria-describedby={described("a-action", "action")} />
      <datalist id="a-actions">{#each ACTIONS as a (a)}<option value={a}></option>{/each}</datalist>
      <FieldError id="a-action" {errors} field="query.action" />
      <p class="hint small" id="hint-a-action">{FILTER_HINT}</p>
    </div>
    <div>
      <label for="a-user">User name</label>
      <input id="a-user" bind:value={username} aria-invalid={err("username") ? "true" : undefined} aria-describedby={described("a-user", "username")} />
      <FieldError id="a-user" {errors} field="query.username" />
      <p class="hint small" id="hint-a-user">{FILTER_HINT}</p>
    </div>
    <div>
      <label for="a-ttype">Object type</label>
      <select id="a-ttype" bind:value={targetType}>
        <option value="">any</option>
        {#each TARGETS as t (t)}<option value={t}>{t}</option>{/each}
      </select>
    </div>
    <div>
      <label for="a-tid">Object id (patient, session…)</label>
      <input id="a-tid" bind:value={targetId} aria-invalid={err("target_id") ? "true" : undefined} aria-describedby={described("a-tid", "target_id")} />
      <FieldError id="a-tid" {errors} field="query.target_id" />
      <p class="hint small" id="hint-a-tid">{FILTER_HINT}</p>
    </div>
    <div>
      <label for="a-since">From (UTC)</label>
      <input id="a-since" type="datetime-local" bind:value={since} aria-invalid={err("since") ? "true" : undefined} aria-describedby={described("a-since", "since", false)} />
      <FieldError id="a-since" {errors} field="query.since" />
    </div>
    <div>
      <label for="a-until">Until (UTC)</label>
      <input id="a-until" type="datetime-local" bind:value={until} aria-invalid={err("until") ? "true" : undefined} aria-describedby={described("a-until", "until", false)} />
      <FieldError id="a-until" {errors} field="query.until" />
    </div>
    <div class="go">
      <button type="submit" class="primary">Filter</button>
      <button type="button" onclick={clear}>Clear</button>
    </div>
  </form>

  {#if error}<p class="field-error" role="alert">{error}</p>{/if}
  <p role="status" class="hint">
    {#if loading}Loading…{:else if count === 0}No row matches.{:else}Rows {skip + 1}–{skip + rows.length} of {count}, newest first.{/if}
  </p>
  <table class="rows">
    <caption class="visually-hidden">Audit rows, newest first</caption>
    <thead>
      <tr><th scope="col">Row</th><th scope="col">Time (UTC)</th><th scope="col">User</th><th scope="col">Action</th><th scope="col">Object</th><th scope="col">Reason</th><th scope="col">Change</th></tr>
    </thead>
    <tbody>
      {#each rows as r (r.seq)}
        <tr>
          <td>{r.seq}</td>
          <td class="nowrap">{r.ts.replace("T", " ").replace(/\.\d+/, "").replace("+00:00", "")}</td>
          <td>{r.username ?? "—"}</td>
          <td><code>{r.action}</code></td>
          <td>{r.target_type}{r.target_id ? ` ${r.target_id.slice(0, 8)}` : ""}</td>
          <td>{r.reason ?? ""}</td>
          <td>
            {#if r.before !== null || r.after !== null}
              <details>
                <summary>before / after</summary>
                {#if r.before !== null}<p class="label">Before</p><pre>{json(r.before)}</pre>{/if}
                {#if r.after !== null}<p class="label">After</p><pre>{json(r.after)}</pre>{/if}
              </details>
            {/if}
          </td>
        </tr>
      {/each}
    </tbody>
  </table>
  <nav class="pager" aria-label="Audit pages">
    <button type="button" onclick={() => page(-1)} disabled={skip === 0 || loading}>← Newer</button>
    <span>Page {Math.floor(skip / PAGE) + 1} of {Math.max(1, Math.ceil(count / PAGE))}</span>
    <button type="button" onclick={() => page(1)} disabled={skip + PAGE >= count || loading}>Older →</button>
  </nav>
{/if}

<style>
  .filters { display: flex; flex-wrap: wrap; gap: 0 1.2rem; align-items: flex-start; }
  .go { padding-top: 2rem; display: flex; gap: 0.5rem; }
  .hint { color: var(--muted); font-size: 0.9rem; }
  .hint.small { font-size: 0.8rem; margin: 0.1rem 0 0; max-width: 14rem; }
  .good { color: var(--ok); font-weight: 700; }
  .bad { color: #a4000f; font-weight: 700; }
  .warn { background: #fff4c2; padding: 0.3rem 0.5rem; border-radius: 4px; }
  .verify { margin-top: 0.5rem; }
  .nowrap { white-space: nowrap; }
  .rows td { vertical-align: top; font-size: 0.92rem; }
  pre { max-width: 40rem; max-height: 16rem; overflow: auto; background: #f0f2f5; padding: 0.4rem; margin: 0.2rem 0; font-size: 0.82rem; }
  .label { margin: 0.3rem 0 0; font-weight: 600; }
  .pager { display: flex; gap: 1rem; align-items: center; margin: 0.7rem 0 1rem; }
  h2 { margin-top: 0; font-size: 1.1rem; }
</style>
