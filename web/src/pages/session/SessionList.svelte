<script lang="ts">
  // All sessions, newest first (the API's order), with their status and st.
  import { api, errorText, type Schemas } from "../../lib/api";
  import { session } from "../../lib/session.svelte";

  let rows = $state<Schemas["SessionPublic"][]>([]);
  let error = $state<string | null>(null);
  let loaded = $state(false);
  let status = $state<"" | "open" | "closed">("");

  async function load(): Promise<void> {
    const { data, error: err } = await api.GET("/api/v1/sessions", {
      params: { query: { status: status === "" ? undefined : status, limit: 200 } },
    });
    loaded = true;
    if (data === undefined) {
      error = errorText(err);
      return;
    }
    error = null;
    rows = data.data;
  }

  $effect(() => {
    void status;
    void load();
  });
</script>

<h1>Sessions</h1>
<div class="toolbar">
  <div>
    <label for="session-status">Show</label>
    <select id="session-status" bind:value={status}>
      <option value="">all sessions</option>
      <option value="open">open sessions</option>
      <option value="closed">closed sessions</option>
    </select>
  </div>
  <div>
    {#if session.can("operator")}
      <a class="button primary" href="#/sessions/new">Open a new session</a>
    {:else}
      <button type="button" disabled aria-describedby="new-reason">Open a new session</button>
      <span id="new-reason" class="reason">Needs the operator role.</span>
    {/if}
  </div>
</div>
{#if error}<p role="alert" class="field-error">{error}</p>{/if}
<table>
  <thead>
    <tr><th scope="col">Opened</th><th scope="col">Patient</th><th scope="col">Operator</th><th scope="col">Status</th><th scope="col">State</th><th scope="col"><span class="visually-hidden">Open</span></th></tr>
  </thead>
  <tbody>
    {#each rows as s (s.id)}
      <tr>
        <td>{new Date(s.created_at).toLocaleString()}</td>
        <td>{s.patient_code}</td>
        <td>{s.operator_username}</td>
        <td><span class={`badge ${s.status}`}>{s.status}</span></td>
        <td>{s.state}</td>
        <td><a href={`#/sessions/${s.id}`}>{s.status === "closed" ? "View" : "Resume"}<span class="visually-hidden"> the session of {s.patient_code}</span></a></td>
      </tr>
    {:else}
      <tr><td colspan="6">{loaded ? "No sessions." : "Loading…"}</td></tr>
    {/each}
  </tbody>
</table>

<style>
  .toolbar { display: flex; gap: 1.5rem; align-items: end; margin-bottom: 1rem; flex-wrap: wrap; }
  .button { display: inline-block; padding: 0.35rem 0.8rem; border-radius: 4px; text-decoration: none; }
  .button.primary { background: var(--accent); color: #fff; }
  .reason { color: var(--muted); font-size: 0.9rem; margin-left: 0.5rem; }
  .badge { padding: 0.05rem 0.45rem; border-radius: 3px; border: 1px solid var(--line); }
  .badge.open { background: #e6f3ea; border-color: var(--ok); }
  .badge.closed { background: #eceef1; }
</style>
