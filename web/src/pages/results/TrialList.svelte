<script lang="ts">
  // The finished trials of every session, newest first, with a status filter.
  import { api, errorText, type Schemas } from "../../lib/api";

  type Trial = Schemas["TrialPublic"];
  type Status = Trial["status"];
  const FINISHED: Status[] = ["completed", "aborted", "tripped", "failed", "interrupted"];

  let status = $state<"" | Status>("");
  let trials = $state<Trial[]>([]);
  let count = $state(0);
  let error = $state<string | null>(null);
  let loading = $state(true);

  async function load(which: "" | Status): Promise<void> {
    loading = true;
    const { data, error: err } = await api.GET("/api/v1/trials", {
      params: { query: which === "" ? { limit: 200 } : { status: [which], limit: 200 } },
    });
    loading = false;
    if (data === undefined) {
      error = errorText(err);
      return;
    }
    error = null;
    trials = data.data;
    count = data.count;
  }

  $effect(() => {
    void load(status);
  });

  function when(iso: string): string {
    return new Date(iso).toLocaleString();
  }
</script>

<h1>Results</h1>
<div class="panel">
  <label for="results-status">Show trials that</label>
  <select id="results-status" bind:value={status}>
    <option value="">ended in any way</option>
    {#each FINISHED as s (s)}
      <option value={s}>{s === "tripped" ? "were tripped by the safety layer" : `are ${s}`}</option>
    {/each}
  </select>
</div>

{#if error !== null}
  <p role="alert" class="field-error">Could not load the trials: {error}</p>
{:else if loading}
  <p>Loading the trials…</p>
{:else if trials.length === 0}
  <p>No trial has ended yet{status ? ` with the status ${status}` : ""}.</p>
{:else}
  <p class="count">{count} trial{count === 1 ? "" : "s"}{count > trials.length ? `, the newest ${trials.length} shown` : ""}.</p>
  <table>
    <caption class="visually-hidden">Finished trials, newest first</caption>
    <thead>
      <tr><th scope="col">Started</th><th scope="col">Protocol</th><th scope="col">Run</th><th scope="col">Kind</th><th scope="col">Status</th><th scope="col">Duration</th><th scope="col">Results</th></tr>
    </thead>
    <tbody>
      {#each trials as t (t.id)}
        <tr>
          <td>{when(t.started_at)}</td>
          <td>{t.protocol_name} v{t.protocol_version}</td>
          <td>{t.run}</td>
          <td>{t.mode}</td>
          <td><span class={`status ${t.status}`}>{t.status}</span>{t.status !== "completed" ? ` (${t.reason})` : ""}</td>
          <td>{t.duration_s.toFixed(1)} s</td>
          <td><a href={`#/results/${t.id}`}>Open results<span class="visually-hidden"> of {t.protocol_name} run {t.run}</span></a></td>
        </tr>
      {/each}
    </tbody>
  </table>
{/if}

<style>
  .count { color: var(--muted); }
  .status { font-weight: 600; }
  .status.tripped, .status.failed { color: #a4000f; }
  .status.completed { color: var(--ok); }
</style>
