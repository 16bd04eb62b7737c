<script lang="ts">
  // The station page: the controller's state and loop timing (live from the stream, and from
  // GET /api/v1/status every 2 s), the supervisor, the operator's actions (restart the
  // controller, reset a fault, return to range: each with a reason, audited; disabled with the
  // reason for roles below operator; the server's refusal shown in words) and the live plots.
  import { onDestroy, onMount } from "svelte";
  import { api, errorText, type Schemas } from "../lib/api";
  import LivePlots from "../lib/LivePlots.svelte";
  import { session } from "../lib/session.svelte";
  import { telemetry } from "../lib/telemetry.svelte";

  let status = $state<Schemas["StatusPublic"] | null>(null);
  let statusError = $state<string | null>(null);
  let timer: ReturnType<typeof setInterval> | null = null;

  async function load(): Promise<void> {
    const { data, error } = await api.GET("/api/v1/status");
    if (data !== undefined) {
      status = data;
      statusError = null;
    } else statusError = errorText(error);
  }
  onMount(() => {
    void load();
    timer = setInterval(() => void load(), 2000);
  });
  onDestroy(() => {
    if (timer !== null) clearInterval(timer);
  });

  type Action = "restart" | "reset" | "range";
  const ACTIONS: { key: Action; label: string; path: "/api/v1/status/controller/restart" | "/api/v1/status/reset-fault" | "/api/v1/status/return-to-range"; help: string }[] = [
    { key: "reset", label: "Reset fault", path: "/api/v1/status/reset-fault", help: "Release the e-stop latch and reset the controller's latched faults." },
    { key: "range", label: "Return to range", path: "/api/v1/status/return-to-range", help: "Power on and slew joints outside the patient's range back inside (0.1 rad/s). Watch the patient; STOP stops it." },
    { key: "restart", label: "Restart controller", path: "/api/v1/status/controller/restart", help: "Restart the supervised controller process (refused while armed or running)." },
  ];
  let reason = $state("");
  let busy = $state<Action | null>(null);
  let answer = $state<{ action: string; ok: boolean; text: string } | null>(null);
  const canOperate = $derived(session.can("operator"));
  const disabledWhy = $derived(
    !canOperate
      ? `Your role (${session.user?.role ?? "none"}) cannot do this: it needs operator or higher.`
      : reason.trim() === ""
        ? "Give a reason first (it is audited)."
        : null,
  );

  async function run(a: (typeof ACTIONS)[number]): Promise<void> {
    busy = a.key;
    answer = null;
    const { data, error, response } = await api.POST(a.path, { body: { reason: reason.trim() } });
    busy = null;
    if (data !== undefined) {
      answer = { action: a.label, ok: data.accepted, text: data.accepted ? `done: ${data.reason}` : `refused: ${data.reason}` };
      if (data.accepted) reason = "";
    } else {
      answer = { action: a.label, ok: false, text: `refused (HTTP ${response.status}): ${errorText(error)}` };
    }
    void load();
  }

  const st = $derived(telemetry.state);
  const c = $derived(status?.controller ?? null);
  function us(v: number | null | undefined): string {
    return v === null || v === undefined ? "—" : `${v.toFixed(0)} µs`;
  }
  function when(iso: string | null | undefined): string {
    return iso ? new Date(iso).toLocaleString() : "—";
  }
</script>

<h1>Station</h1>

<div class="cols">
  <section class="panel" aria-labelledby="ctl-h">
    <h2 id="ctl-h">Controller</h2>
    {#if statusError}<p class="field-error" role="alert">Status unavailable: {statusError}</p>{/if}
    <dl class="kv">
      <dt>Station</dt><dd>{c?.station ?? telemetry.hello?.station ?? "—"}</dd>
      <dt>State (live)</dt><dd data-testid="station-state">{telemetry.connected ? (st?.state ?? "—") : `${c?.safety_state ?? "unknown"} (from the 2 s status poll: no live stream)`}</dd>
      <dt>Mode</dt><dd>{st?.mode ?? c?.mode ?? "—"}</dd>
      <dt>Attached / alive</dt><dd>{c ? `${c.attached ? "attached" : "not attached"}, ${c.alive ? "alive" : "NOT alive"}` : "—"}</dd>
      <dt>Process id</dt><dd>{c?.pid ?? "—"}</dd>
      <dt>Heartbeat age</dt><dd>{c?.heartbeat_age_s == null ? "—" : `${(c.heartbeat_age_s * 1000).toFixed(0)} ms`}{c?.heartbeat_withheld ? " (withheld: e-stop latched)" : ""}</dd>
      <dt>Faults</dt><dd>{(c?.faults ?? []).length ? c?.faults.join(", ") : "none"}</dd>
      {#if c?.estop_latched_at}<dt>E-stop latched</dt><dd>{when(c.estop_latched_at)} ({c.estop_acknowledged ? "acknowledged by the controller" : "not yet acknowledged"})</dd>{/if}
      {#if c?.error}<dt>Error</dt><dd class="field-error">{c.error}</dd>{/if}
    </dl>
  </section>

  <section class="panel" aria-labelledby="timing-h">
    <h2 id="timing-h">Loop timing</h2>
    <table>
      <thead><tr><th scope="col"></th><th scope="col">live (10 s)</th><th scope="col">last 10 s</th><th scope="col">since start</th></tr></thead>
      <tbody>
        <tr><th scope="row">missed deadlines</th><td>{st?.timing?.missed_10s ?? "—"}</td><td>{c?.last_10s?.missed ?? "—"}</td><td>{c?.since_start?.missed ?? "—"}</td></tr>
        <tr><th scope="row">lateness p50</th><td>—</td><td>{us(c?.last_10s?.late_p50_us)}</td><td>{us(c?.since_start?.late_p50_us)}</td></tr>
        <tr><th scope="row">lateness p99</th><td>{us(st?.timing?.p99_lateness_us_10s)}</td><td>{us(c?.last_10s?.late_p99_us)}</td><td>{us(c?.since_start?.late_p99_us)}</td></tr>
        <tr><th scope="row">lateness max</th><td>{us(st?.timing?.max_lateness_us_10s)}</td><td>{us(c?.last_10s?.late_max_us)}</td><td>{us(c?.since_start?.late_max_us)}</td></tr>
        <tr><th scope="row">compute p99</th><td>—</td><td>{us(c?.last_10s?.compute_p99_us)}</td><td>{us(c?.since_start?.compute_p99_us)}</td></tr>
        <tr><th scope="row">lost samples</th><td>—</td><td>{c?.last_10s?.lost_samples ?? "—"}</td><td>{c?.since_start?.lost_samples ?? "—"}</td></tr>
      </tbody>
    </table>
  </section>

  <section class="panel" aria-labelledby="sup-h">
    <h2 id="sup-h">Supervisor</h2>
    {#if c?.supervised && c.supervisor}
      <dl class="kv">
        <dt>State</dt><dd>{st?.supervisor?.state ?? (c.supervisor.running ? "running" : "stopped")}</dd>
        <dt>Restarts</dt><dd>{st?.supervisor?.restarts ?? c.supervisor.restarts}</dd>
        <dt>Started</dt><dd>{when(c.supervisor.started_at)}</dd>
        {#if c.supervisor.died_at}<dt>Last died</dt><dd>{when(c.supervisor.died_at)} in {c.supervisor.died_in_state ?? "?"} (exit code {c.supervisor.exit_code ?? "?"})</dd>{/if}
        {#if c.supervisor.auto_restart_blocked}<dt>Auto restart</dt><dd class="field-error">blocked: {c.supervisor.auto_restart_blocked}</dd>{/if}
      </dl>
    {:else}
      <p>{c ? "The controller is not supervised by this server." : "—"}</p>
    {/if}
  </section>

  <section class="panel" aria-labelledby="act-h">
    <h2 id="act-h">Actions</h2>
    <label for="action-reason">Reason (audited)</label>
    <input id="action-reason" class="reason" bind:value={reason} disabled={!canOperate} placeholder="e.g. sensor cable reseated" />
    <ul class="actions">
      {#each ACTIONS as a (a.key)}
        <li>
          <button class="primary" disabled={disabledWhy !== null || busy !== null} aria-describedby={`why-${a.key}`} onclick={() => run(a)}>
            {busy === a.key ? `${a.label}…` : a.label}
          </button>
          <span id={`why-${a.key}`} class="why">{disabledWhy ?? a.help}</span>
        </li>
      {/each}
    </ul>
    {#if answer}
      <p role="status" class:field-error={!answer.ok} class="answer">{answer.action}: {answer.text}</p>
    {/if}
  </section>
</div>

<h2>Live plots</h2>
<LivePlots />

<style>
  .cols { display: grid; grid-template-columns: repeat(auto-fit, minmax(22rem, 1fr)); gap: 0 1rem; }
  .kv { display: grid; grid-template-columns: max-content 1fr; gap: 0.2rem 0.8rem; margin: 0; }
  .kv dt { font-weight: 600; color: var(--muted); }
  .kv dd { margin: 0; }
  h2 { margin-top: 0; font-size: 1.15rem; }
  .reason { width: 100%; }
  .actions { list-style: none; padding: 0; margin: 0.6rem 0 0; display: flex; flex-direction: column; gap: 0.45rem; }
  .actions li { display: grid; grid-template-columns: 11rem 1fr; gap: 0.6rem; align-items: center; }
  .why { font-size: 0.88rem; color: var(--muted); }
  .answer { margin: 0.6rem 0 0; }
</style>
