<script lang="ts">
  // The stations of the installation (every role, read-only): GET /stations every 2 s. Each
  // station's state (online/offline, from its server's liveness), its controller as its own
  // server sees it, who is on it and the session it runs, and when its server was last seen.
  // Nothing here acts on a station: the console of one station never controls another
  // (docs/stations.md); this console's own station is marked and has its own page.
  import { onDestroy, onMount } from "svelte";
  import { api, errorText, type Schemas } from "../lib/api";

  const REFRESH_MS = 2000;

  let rows = $state<Schemas["StationPublic"][]>([]);
  let freshS = $state(5);
  let error = $state<string | null>(null);
  let loaded = $state(false);
  let updated = $state<Date | null>(null);
  let timer: ReturnType<typeof setInterval> | undefined;

  async function load(): Promise<void> {
    const { data, error: e } = await api.GET("/api/v1/stations");
    loaded = true;
    if (data === undefined) {
      error = errorText(e);
      return;
    }
    error = null;
    rows = data.data;
    freshS = data.fresh_within_s;
    updated = new Date();
  }

  onMount(() => {
    void load();
    timer = setInterval(() => void load(), REFRESH_MS);
  });
  onDestroy(() => clearInterval(timer));

  const online = $derived(rows.filter((r) => r.state === "online").length);

  function controllerText(r: Schemas["StationPublic"]): string {
    if (r.state === "offline") return "unknown (server offline)";
    if (!r.controller_alive) return "not connected";
    const state = r.safety_state ?? "?";
    return r.mode ? `${state}, ${r.mode}` : state;
  }

  function age(s: number): string {
    if (s < 60) return `${s.toFixed(0)} s ago`;
    if (s < 3600) return `${(s / 60).toFixed(0)} min ago`;
    if (s < 86400) return `${(s / 3600).toFixed(1)} h ago`;
    return `${(s / 86400).toFixed(1)} d ago`;
  }
</script>

<h1>Stations</h1>
<p class="lead">
  Every station of this installation, as its own server reports it (refreshed every
  {REFRESH_MS / 1000} s; a station whose server has not reported for more than {freshS} s is
  offline). Read-only: a station is run from its own console.
</p>

{#if error}
  <p class="error" role="alert">The stations could not be read: {error}</p>
{/if}

{#if !loaded}
  <p>Loading the stations…</p>
{:else if rows.length === 0}
  <p>No station has registered yet.</p>
{:else}
  <p class="summary" aria-live="polite">
    {online} of {rows.length} station{rows.length === 1 ? "" : "s"} online{#if updated}; updated
      {updated.toLocaleTimeString()}{/if}.
  </p>
  <table>
    <caption class="visually-hidden">Stations, by name</caption>
    <thead>
      <tr>
        <th scope="col">Station</th>
        <th scope="col">State</th>
        <th scope="col">Controller</th>
        <th scope="col">Operator</th>
        <th scope="col">Session (patient)</th>
        <th scope="col">Trial</th>
        <th scope="col">Server</th>
        <th scope="col">Last seen</th>
      </tr>
    </thead>
    <tbody>
      {#each rows as r (r.name)}
        <tr class:offline={r.state === "offline"} class:mine={r.this_server}>
          <th scope="row">
            {r.name}
            {#if r.this_server}<span class="tag">this console</span>{/if}
          </th>
          <td>
            <span class="state" class:on={r.state === "online"} class:off={r.state === "offline"}>
              <span aria-hidden="true">{r.state === "online" ? "●" : "○"}</span>
              {r.state === "online" ? "Online" : r.stopped_at ? "Offline (stopped)" : "Offline"}
            </span>
          </td>
          <td>
            <span class:fault={r.state === "online" && r.latched_fault}>{controllerText(r)}</span>
            {#if r.state === "online" && r.latched_fault}
              <span class="tag fault-tag">fault latched</span>
            {/if}
            {#if r.state === "online" && r.faults.length > 0}
              <div class="faults">{r.faults.join(", ")}</div>
            {/if}
          </td>
          <td>{r.operator_username ?? "—"}</td>
          <td>
            {#if r.session_id}
              <span class="code">{r.patient_code ?? "?"}</span>
              <div class="id" title={r.session_id}>{r.session_id.slice(0, 8)}</div>
            {:else}
              —
            {/if}
          </td>
          <td>{r.trial_id ? `running (${r.trial_id.slice(0, 8)})` : "—"}</td>
          <td>
            {r.host}, pid {r.pid}
            <div class="id">{r.backend}</div>
          </td>
          <td>
            <time datetime={r.last_seen_at}>{age(r.last_seen_age_s)}</time>
          </td>
        </tr>
      {/each}
    </tbody>
  </table>
{/if}

<style>
  .lead { max-width: 60rem; color: #33404d; }
  .summary { font-weight: 600; }
  table { border-collapse: collapse; width: 100%; max-width: 80rem; }
  th, td { text-align: left; padding: 0.45rem 0.6rem; border-bottom: 1px solid #d5dbe1; vertical-align: top; }
  thead th { background: #eef1f4; font-size: 0.9rem; }
  tbody th { font-weight: 700; }
  tr.mine { background: #f3f8fd; }
  tr.offline td, tr.offline th { color: #5b6670; }
  .state { font-weight: 700; white-space: nowrap; }
  .state.on { color: #17622e; }
  .state.off { color: #8a1c1c; }
  .fault { color: #8a1c1c; font-weight: 700; }
  .tag { display: inline-block; margin-left: 0.4rem; padding: 0 0.35rem; border: 1px solid #5d7a99; border-radius: 3px; font-size: 0.75rem; font-weight: 600; color: #1f3a57; }
  .fault-tag { border-color: #8a1c1c; color: #8a1c1c; }
  .faults { font-size: 0.8rem; color: #8a1c1c; }
  .id { font-size: 0.8rem; color: #4d5964; font-family: monospace; }
  .code { font-weight: 600; }
  .error { color: #8a1c1c; font-weight: 600; }
  .visually-hidden { position: absolute; width: 1px; height: 1px; overflow: hidden; clip: rect(0 0 0 0); white-space: nowrap; }
</style>
