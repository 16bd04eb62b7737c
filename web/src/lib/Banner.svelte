<script lang="ts">
  // The safety banner, sticky at the top of every logged-in page: STOP (button and the F2 key,
  // any role), the controller's state and mode, the alarms by IEC 60601-1-8 priority (every
  // latched fault with its sentence), heartbeat, loop timing, supply pressure, the patient's
  // limits in force, the connection, and the alarm log.
  import { onDestroy, onMount, untrack } from "svelte";
  import { csrfToken } from "./api";
  import { alarms, conditions, SUPPLY_LOW_PA, type Priority } from "./alarms.svelte";
  import { session } from "./session.svelte";
  import { telemetry, WATCHDOG_MS } from "./telemetry.svelte";

  /** The documented STOP shortcut (docs/console.md): one key, no modifier, works everywhere. */
  const STOP_KEY = "F2";
  const SUPPLY_FULL_PA = 8.0e6;

  let stopAnswer = $state<{ ok: boolean; text: string; at: string } | null>(null);
  let stopBusy = $state(false);
  let logOpen = $state(false);
  let everConnected = $state(false);
  let lastRestarts = -1;
  let restartSeenAt = $state(0);

  /** POST the e-stop at once: no await before the request leaves (fetch, keepalive). */
  function stop(): void {
    const token = csrfToken();
    const headers: Record<string, string> = {};
    if (token !== null) headers["X-CSRF-Token"] = token;
    const sent = fetch("/api/v1/status/estop", {
      method: "POST",
      headers,
      credentials: "same-origin",
      keepalive: true,
      cache: "no-store",
    });
    stopBusy = true;
    const at = new Date().toLocaleTimeString();
    sent
      .then(async (r) => {
        let body: Record<string, unknown> = {};
        try {
          body = (await r.json()) as Record<string, unknown>;
        } catch {
          // no JSON: the status says it
        }
        if (r.status === 200 || r.status === 202) {
          const delivered = body.delivered === true ? "delivered" : "not delivered";
          const accepted = body.accepted === true ? "accepted" : "not accepted";
          const detail = typeof body.detail === "string" ? body.detail : String(body.reason ?? "");
          stopAnswer = { ok: r.status === 200, text: `STOP ${delivered}, ${accepted}: ${detail}`, at };
        } else {
          const detail = typeof body.detail === "string" ? body.detail : r.statusText;
          stopAnswer = { ok: false, text: `STOP refused (HTTP ${r.status}): ${detail}`, at };
        }
      })
      .catch((e: unknown) => {
        stopAnswer = { ok: false, text: `STOP could not be sent: ${String(e)} — use the hardware e-stop`, at };
      })
      .finally(() => {
        stopBusy = false;
      });
  }

  function onKey(e: KeyboardEvent): void {
    if (e.key === STOP_KEY && !e.repeat && !e.ctrlKey && !e.altKey && !e.metaKey) {
      e.preventDefault();
      e.stopPropagation();
      stop();
    }
  }

  onMount(() => {
    window.addEventListener("keydown", onKey, { capture: true });
    telemetry.start();
  });
  onDestroy(() => {
    window.removeEventListener("keydown", onKey, { capture: true });
    telemetry.stop();
  });

  const st = $derived(telemetry.state);
  const notResponding = $derived.by(() => {
    void telemetry.now;
    return telemetry.controllerNotResponding();
  });
  const hbAge = $derived.by(() => {
    void telemetry.now;
    return telemetry.heartbeatAgeS();
  });

  /** As the server last saw it; aged here only once it is stale (between the 10 Hz state
   *  messages ageing would make a healthy heartbeat look up to 100 ms old). */
  const hbShown = $derived(!telemetry.connected ? null : notResponding ? hbAge : (st?.controller_heartbeat_age_s ?? null));

  $effect(() => {
    if (telemetry.connected) everConnected = true;
  });
  $effect(() => {
    const r = st?.supervisor?.restarts;
    if (r === undefined || r === null) return;
    if (lastRestarts >= 0 && r > lastRestarts) restartSeenAt = Date.now();
    lastRestarts = r;
  });
  $effect(() => {
    const conds = conditions({
      connected: telemetry.connected,
      problem: telemetry.lastProblem,
      everConnected,
      graceOver: telemetry.now - telemetry.startedAt > WATCHDOG_MS,
      state: st,
      notResponding,
      heartbeatAgeS: hbAge,
      restartSeenAt,
      restarts: st?.supervisor?.restarts ?? 0,
      now: telemetry.now,
    });
    untrack(() => alarms.update(conds, Date.now()));
  });

  const LABEL: Record<Priority, string> = { high: "HIGH", medium: "MEDIUM", low: "LOW" };
  const ackBy = $derived(session.user?.username ?? "unknown");

  function fmt(v: number | null | undefined, digits: number, unit: string): string {
    return v === null || v === undefined || !Number.isFinite(v) ? "—" : `${v.toFixed(digits)} ${unit}`;
  }
  const supplyPct = $derived(
    st?.supply_pressure_pa == null ? 0 : Math.max(0, Math.min(100, (100 * st.supply_pressure_pa) / SUPPLY_FULL_PA)),
  );
  const JOINTS = ["q1", "q2", "q3", "q4"];
  const stateClass = $derived(
    !telemetry.connected ? "unknown" : st?.estop_active || st?.state === "FAULT" || st?.state === "ESTOP" ? "bad" : st?.state === "RUNNING" || st?.state === "ARMED" ? "live" : "ok",
  );
</script>

<header
  class="banner"
  class:flash={alarms.flashing}
  class:high={alarms.top === "high"}
  aria-label="Safety banner"
  title={`Safety banner. Emergency stop: the STOP button or the ${STOP_KEY} key, from any page.`}
>
  <div class="row main">
    <div class="stopbox">
      <button
        class="stop"
        onclick={stop}
        aria-keyshortcuts={STOP_KEY}
        aria-label={`STOP (emergency stop, key ${STOP_KEY})`}
        title={`Emergency stop: cuts the power. Shortcut: ${STOP_KEY}, from any page.`}
      >
        STOP
      </button>
      <span class="hint">key {STOP_KEY}</span>
    </div>

    <dl class="facts">
      <div class={`fact state ${stateClass}`}>
        <dt>Controller</dt>
        <dd data-testid="controller-state">
          {#if !telemetry.connected}unknown{:else if st?.connected === false}not attached{:else}{st?.state ?? "—"}{#if st?.estop_active && st.state !== "ESTOP"} (E-STOP){/if}{/if}
        </dd>
        <dd class="sub">mode {st?.mode ?? "—"}{#if st?.trial} · trial {st.trial.progress_pct.toFixed(0)} %{/if}</dd>
      </div>
      <div class="fact">
        <dt>Heartbeat</dt>
        <dd class:warn={notResponding}>
          {#if !telemetry.connected || st?.connected === false}—{:else if notResponding}NOT RESPONDING{:else}ok{/if}
        </dd>
        <dd class="sub">{hbShown === null ? "—" : `${(hbShown * 1000).toFixed(0)} ms old`}</dd>
      </div>
      <div class="fact">
        <dt>Loop (10 s)</dt>
        <dd class:warn={(st?.timing?.missed_10s ?? 0) > 0}>{st?.timing ? `${st.timing.missed_10s} missed` : "—"}</dd>
        <dd class="sub">p99 late {fmt(st?.timing?.p99_lateness_us_10s, 0, "µs")}</dd>
      </div>
      <div class="fact supply">
        <dt>Supply</dt>
        <dd class:warn={st?.supply_pressure_pa != null && st.supply_pressure_pa < SUPPLY_LOW_PA}>
          {fmt(st?.supply_pressure_pa == null ? null : st.supply_pressure_pa / 1e6, 2, "MPa")}
        </dd>
        <dd class="sub">
          <span class="bar" role="meter" aria-label="Supply pressure" aria-valuemin={0} aria-valuemax={8} aria-valuenow={st?.supply_pressure_pa == null ? undefined : st.supply_pressure_pa / 1e6} aria-valuetext={fmt(st?.supply_pressure_pa == null ? null : st.supply_pressure_pa / 1e6, 2, "MPa")}>
            <span class="fill" class:low={st?.supply_pressure_pa != null && st.supply_pressure_pa < SUPPLY_LOW_PA} style:width={`${supplyPct}%`}></span>
          </span>
        </dd>
      </div>
      <div class="fact limits">
        <dt>Patient limits</dt>
        {#if st?.limits}
          <dd class="sub lim">
            {#each JOINTS as j, i (j)}
              <span>{j} {st.limits.q_min_deg[i].toFixed(0)}…{st.limits.q_max_deg[i].toFixed(0)}° ≤{st.limits.tau_max_nm[i].toFixed(0)} N m</span>
            {/each}
          </dd>
        {:else}
          <dd class="sub">none in force</dd>
        {/if}
      </div>
      <div class="fact conn" class:bad={!telemetry.connected}>
        <dt>Connection</dt>
        <dd data-testid="connection">{telemetry.connected ? "live" : "LOST"}</dd>
        <dd class="sub">{telemetry.connected ? `${telemetry.framesPerS} frames/s` : "reconnecting…"}</dd>
      </div>
    </dl>
  </div>

  <div class="row alarms">
    <ul class="alarmlist" aria-label="Active alarms" aria-live="assertive">
      {#each alarms.sorted as a (a.key)}
        <li class={`alarm ${a.priority}`} class:acked={a.acked}>
          <span class="prio">{LABEL[a.priority]}</span>
          <span class="text">{a.text}</span>
          {#if a.acked}
            <span class="ackd">acknowledged</span>
          {:else}
            <button class="ack" onclick={() => alarms.ack(a.key, ackBy)} aria-label={`Acknowledge: ${a.text}`}>Ack</button>
          {/if}
        </li>
      {:else}
        <li class="alarm none">No alarms</li>
      {/each}
    </ul>
    <div class="side">
      {#if stopBusy}<p class="stopanswer" role="status">STOP sent…</p>{/if}
      {#if stopAnswer}
        <p class="stopanswer" class:bad={!stopAnswer.ok} role="status">{stopAnswer.at}: {stopAnswer.text}</p>
      {/if}
      <button class="logbtn" aria-expanded={logOpen} aria-controls="alarm-log" onclick={() => (logOpen = !logOpen)}>
        Alarm log ({alarms.log.length})
      </button>
    </div>
  </div>

  {#if logOpen}
    <section id="alarm-log" class="log" aria-label="Alarm log">
      <table>
        <caption class="visually-hidden">Alarm log, newest first</caption>
        <thead><tr><th scope="col">Raised</th><th scope="col">Priority</th><th scope="col">Alarm</th><th scope="col">Cleared</th><th scope="col">Acknowledged</th></tr></thead>
        <tbody>
          {#each alarms.log as e (e.id)}
            <tr>
              <td>{new Date(e.raisedAt).toLocaleTimeString()}</td>
              <td><span class={`tag ${e.priority}`}>{LABEL[e.priority]}</span></td>
              <td>{e.text}</td>
              <td>{e.clearedAt ? new Date(e.clearedAt).toLocaleTimeString() : "active"}</td>
              <td>{e.ackedBy ? `${e.ackedBy} at ${new Date(e.ackedAt ?? "").toLocaleTimeString()}` : "—"}</td>
            </tr>
          {:else}
            <tr><td colspan="5">No alarms since this tab opened.</td></tr>
          {/each}
        </tbody>
      </table>
    </section>
  {/if}
</header>

<style>
  .banner {
    position: sticky;
    top: 0;
    z-index: 100;
    background: #14202c;
    color: #fff;
    border-bottom: 4px solid #14202c;
    padding: 0.4rem 0.75rem;
  }
  .banner.high { border-bottom-color: var(--alarm-high); }
  .row { display: flex; gap: 0.75rem; align-items: stretch; }
  .main { align-items: center; }
  .stopbox { display: flex; flex-direction: column; align-items: center; }
  .stop {
    background: #d0021b;
    color: #fff;
    font-size: 1.6rem;
    font-weight: 800;
    letter-spacing: 0.08em;
    min-width: 8rem;
    min-height: 3.6rem;
    border: 3px solid #fff;
    border-radius: 8px;
    box-shadow: 0 0 0 2px #d0021b;
  }
  .stop:hover { background: #a80016; }
  .stop:active { background: #7d0010; }
  .hint { font-size: 0.75rem; color: #cfd8e3; }
  .facts { display: flex; flex-wrap: wrap; gap: 0.4rem; margin: 0; flex: 1; }
  .fact { background: #22303f; border-radius: 5px; padding: 0.25rem 0.6rem; min-width: 7.5rem; }
  .fact dt { font-size: 0.72rem; text-transform: uppercase; letter-spacing: 0.05em; color: #b9c6d4; }
  .fact dd { margin: 0; font-size: 1.05rem; font-weight: 700; }
  .fact dd.sub { font-size: 0.8rem; font-weight: 400; color: #dbe3ec; }
  .fact .warn { color: #ffd84d; }
  .state.ok dd:first-of-type { color: #7ee2a0; }
  .state.live dd:first-of-type { color: #8fd3ff; }
  .state.bad { background: #7d0010; }
  .state.unknown dd:first-of-type { color: #cfd8e3; }
  .conn.bad { background: #7d0010; }
  .lim { display: grid; grid-template-columns: 1fr 1fr; column-gap: 0.6rem; }
  .bar { display: inline-block; width: 7rem; height: 0.6rem; background: #445566; border-radius: 3px; overflow: hidden; vertical-align: middle; }
  .fill { display: block; height: 100%; background: #7ee2a0; }
  .fill.low { background: var(--alarm-medium); }

  .alarms { margin-top: 0.35rem; align-items: flex-start; }
  .alarmlist { list-style: none; margin: 0; padding: 0; flex: 1; display: flex; flex-direction: column; gap: 0.2rem; }
  .alarm { display: flex; align-items: center; gap: 0.6rem; padding: 0.2rem 0.5rem; border-radius: 4px; font-weight: 600; }
  .alarm.none { background: #1d3b2a; color: #bff0cf; font-weight: 400; }
  .alarm.high { background: var(--alarm-high); color: #fff; border: 3px solid #fff; }
  .alarm.medium { background: var(--alarm-medium); color: #15181d; }
  .alarm.low { background: var(--alarm-low); color: #0b1a1f; }
  .prio { font-size: 0.75rem; font-weight: 800; padding: 0.05rem 0.35rem; border: 2px solid currentColor; border-radius: 3px; min-width: 4.6rem; text-align: center; }
  .text { flex: 1; }
  .ack { padding: 0.1rem 0.6rem; font-weight: 700; }
  .ackd { font-size: 0.8rem; font-weight: 400; font-style: italic; }
  .side { display: flex; flex-direction: column; align-items: flex-end; gap: 0.25rem; max-width: 32rem; }
  .stopanswer { margin: 0; font-size: 0.85rem; background: #1d3b2a; padding: 0.2rem 0.45rem; border-radius: 4px; }
  .stopanswer.bad { background: #5a3a00; }
  .logbtn { padding: 0.15rem 0.6rem; }
  .log { background: #fff; color: var(--fg); margin-top: 0.4rem; border-radius: 4px; max-height: 40vh; overflow: auto; }
  .tag { font-weight: 800; padding: 0 0.3rem; border-radius: 3px; }
  .tag.high { background: var(--alarm-high); color: #fff; }
  .tag.medium { background: var(--alarm-medium); }
  .tag.low { background: var(--alarm-low); }

  @keyframes flash {
    0%, 49% { background: var(--alarm-high); }
    50%, 100% { background: #5c0010; }
  }
  @keyframes flash-medium {
    0%, 49% { background: var(--alarm-medium); }
    50%, 100% { background: #8a6e00; color: #fff; }
  }
  /* IEC 60601-1-8: high priority flashes at 1.4-2.8 Hz (here 2 Hz), medium at 0.4-0.8 Hz
     (here 0.625 Hz), low does not flash; an acknowledgement stops the flash */
  .alarm.high:not(.acked) { animation: flash 0.5s steps(1) infinite; }
  .alarm.medium:not(.acked) { animation: flash-medium 1.6s steps(1) infinite; }
  @media (prefers-reduced-motion: reduce) {
    .alarm.high:not(.acked), .alarm.medium:not(.acked) { animation: none; }
    .alarm.high:not(.acked) { background: var(--alarm-high); border: 6px solid #fff; }
    .alarm.medium:not(.acked) { border: 4px solid #15181d; }
  }
</style>
