<script lang="ts">
  // The overview: the station at a glance (state, alarms, trial, connection) and where to go
  // next (start a session, patients, the station page).
  import { alarms } from "../lib/alarms.svelte";
  import { session } from "../lib/session.svelte";
  import { telemetry } from "../lib/telemetry.svelte";

  const st = $derived(telemetry.state);
  const high = $derived(alarms.active.filter((a) => a.priority === "high").length);
  const medium = $derived(alarms.active.filter((a) => a.priority === "medium").length);
  const ready = $derived(
    telemetry.connected && st?.connected === true && !st.latched_fault && !st.estop_active && high === 0,
  );
</script>

<h1>Overview</h1>

<section class="panel summary" aria-labelledby="station-h">
  <h2 id="station-h">Station {telemetry.hello?.station ?? ""}</h2>
  <p class="verdict" class:ok={ready} class:bad={!ready}>
    {#if !telemetry.connected}
      The console has no connection to the server's telemetry: the state is unknown.
    {:else if st?.connected !== true}
      No controller is attached: the station cannot move.
    {:else if ready}
      Ready: controller {st.state ?? "?"} in mode {st.mode ?? "?"}, no high-priority alarm.
    {:else}
      Not ready: {high} high-priority alarm{high === 1 ? "" : "s"} (see the banner){st?.estop_active ? ", e-stop active" : ""}.
    {/if}
  </p>
  <dl class="kv">
    <dt>Controller</dt><dd>{st?.state ?? "—"} / {st?.mode ?? "—"}</dd>
    <dt>Alarms</dt><dd>{high} high, {medium} medium, {alarms.active.length - high - medium} low</dd>
    <dt>Trial</dt><dd>{st?.trial ? `${st.trial.id}: ${st.trial.progress_pct.toFixed(0)} %${st.trial.time_left_s != null ? `, ${st.trial.time_left_s.toFixed(0)} s left` : ""}` : "none running"}</dd>
    <dt>Telemetry</dt><dd>{telemetry.connected ? `${telemetry.framesPerS} frames/s, ${telemetry.droppedTotal} dropped` : "not connected"}</dd>
  </dl>
</section>

<section class="panel" aria-labelledby="next-h">
  <h2 id="next-h">Start</h2>
  <ul class="links">
    <li><a href="#/sessions">Start a session</a>{session.can("operator") ? "" : " (operators and clinicians run sessions; you can look)"}</li>
    <li><a href="#/patients">Patients</a></li>
    <li><a href="#/station">Station: controller, loop timing, live plots, fault reset</a></li>
    <li><a href="#/results">Results</a></li>
  </ul>
  <p class="hint">Emergency stop: the red STOP button at the top of every page, or the <kbd>F2</kbd> key.</p>
</section>

<style>
  h2 { margin-top: 0; font-size: 1.15rem; }
  .verdict { font-weight: 700; padding: 0.45rem 0.6rem; border-radius: 4px; border-left: 6px solid; }
  .verdict.ok { background: #e3f4e8; border-color: var(--ok); }
  .verdict.bad { background: #fde8ea; border-color: var(--alarm-high); }
  .kv { display: grid; grid-template-columns: max-content 1fr; gap: 0.2rem 0.8rem; margin: 0; }
  .kv dt { font-weight: 600; color: var(--muted); }
  .kv dd { margin: 0; }
  .links li { margin: 0.3rem 0; }
  kbd { border: 1px solid var(--line); border-radius: 3px; padding: 0 0.3rem; background: #fff; }
  .hint { color: var(--muted); }
</style>
