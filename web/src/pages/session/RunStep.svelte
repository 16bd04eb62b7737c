<script lang="ts">
  // Step 5: run the trial. The readiness (fit, don checklist, controller, no latched fault) with
  // what blocks; the start (`POST /sessions/{id}/trials`) does, in the server, the interlocks,
  // the dry-run on the patient's arm, the patient's limits and the program sent to the station,
  // power on (from OFF), arm and start: each is shown, and a refusal says which and why. Then the
  // progress (block, time left, the station's safety state) polled at 4 Hz, Abort, the live plots
  // and the 3D view. A reload while a trial runs picks its progress up again (the server's).
  import LivePlots from "../../lib/LivePlots.svelte";
  import View3D from "../../lib/View3D.svelte";
  import { api, errorText, type Schemas } from "../../lib/api";
  import { route } from "../../lib/router.svelte";
  import { session } from "../../lib/session.svelte";
  import { clock, type SessionState } from "./steps";

  interface Props {
    st: SessionState;
    reload: () => Promise<void>;
    onnext: () => void;
  }
  let { st, reload, onnext }: Props = $props();

  type Phase = "idle" | "starting" | "running" | "ended" | "refused";
  const START_STEPS = [
    { key: "interlocks", label: "Interlocks", what: "session open, fit, don checklist, controller, no latched fault" },
    { key: "dryrun", label: "Dry-run", what: "no trip predicted on the patient's arm" },
    { key: "program", label: "Limits & program", what: "patient limits and the program sent to the station" },
    { key: "power", label: "Power", what: "power enable on (OFF → IDLE)" },
    { key: "arm", label: "Arm", what: "the first sample checked against the arm's pose (IDLE → ARMED)" },
    { key: "start", label: "Start", what: "the program plays (ARMED → RUNNING)" },
  ] as const;

  let protocols = $state<Schemas["ProtocolPublic"][]>([]);
  let protocolId = $state("");
  let readiness = $state<Schemas["Readiness"] | null>(null);
  let safety = $state<Schemas["SafetyPublic"] | null>(null);
  let phase = $state<Phase>("idle");
  let refusal = $state<string | null>(null);
  let trialId = $state<string | null>(null);
  let progress = $state<Schemas["TrialProgress"] | null>(null);
  let error = $state<string | null>(null);
  let abortReason = $state("stopped by the operator");

  const closed = $derived(st.session.status === "closed");
  const protocol = $derived(protocols.find((p) => p.id === protocolId) ?? null);

  async function refreshReadiness(): Promise<void> {
    const [r, s] = await Promise.all([
      api.GET("/api/v1/sessions/{session_id}/readiness", { params: { path: { session_id: st.session.id } } }),
      api.GET("/api/v1/status/safety"),
    ]);
    readiness = r.data ?? null;
    safety = s.data ?? null;
  }

  $effect(() => {
    void api.GET("/api/v1/protocols", { params: { query: { limit: 200 } } }).then(({ data }) => {
      protocols = data?.data ?? [];
      const fromUrl = new URLSearchParams(route.path.split("?")[1] ?? "").get("protocol");
      const last = st.trials.at(-1)?.protocol_id;
      protocolId = [fromUrl, last].find((x) => x && protocols.some((p) => p.id === x)) ?? "";
    });
    // A trial that still runs (after a reload): follow it.
    const running = st.trials.find((t) => t.status === "running" || t.status === "starting");
    if (running) {
      trialId = running.id;
      phase = "running";
    }
    void refreshReadiness();
    const t = setInterval(() => {
      if (phase !== "running" && phase !== "starting") void refreshReadiness();
    }, 2000);
    return () => clearInterval(t);
  });

  // The progress at ~4 Hz while the trial runs.
  $effect(() => {
    if (phase !== "running" || trialId === null) return;
    const id = trialId;
    let stopped = false;
    const tick = async (): Promise<void> => {
      const { data } = await api.GET("/api/v1/trials/{trial_id}/progress", { params: { path: { trial_id: id } } });
      if (stopped || data === undefined) return;
      progress = data;
      if (data.status !== "running" && data.status !== "starting") {
        phase = "ended";
        await reload();
        void refreshReadiness();
      }
    };
    void tick();
    const t = setInterval(() => void tick(), 250);
    return () => {
      stopped = true;
      clearInterval(t);
    };
  });

  async function start(): Promise<void> {
    if (!protocol) return;
    phase = "starting";
    refusal = null;
    progress = null;
    error = null;
    const { data, error: err } = await api.POST("/api/v1/sessions/{session_id}/trials", {
      params: { path: { session_id: st.session.id } },
      body: { protocol_id: protocol.id },
    });
    if (data === undefined) {
      phase = "refused";
      refusal = errorText(err);
      void refreshReadiness();
      return;
    }
    trialId = data.id;
    phase = "running";
    await reload();
  }

  // The arm sank outside the patient's range while unpowered: neither power-on nor a start is
  // granted until the controller slews it back (operator; audited; watch the patient).
  let resetMessage = $state<string | null>(null);
  const needsReturn = $derived(
    (refusal ?? "").includes("return_to_range") || (resetMessage ?? "").includes("return_to_range"),
  );
  let returning = $state(false);
  let returnMessage = $state<string | null>(null);
  let returnReason = $state("the arm sank outside the patient's range while unpowered");

  async function returnToRange(): Promise<void> {
    returning = true;
    returnMessage = null;
    const { data, error: err } = await api.POST("/api/v1/status/return-to-range", {
      body: { reason: returnReason.trim() || "the arm sank outside the patient's range" },
    });
    if (data === undefined || !data.accepted) {
      returning = false;
      returnMessage = `Refused: ${data ? data.reason : errorText(err)}`;
      return;
    }
    // Wait (up to 25 s) until the station holds in IDLE (the return's slew is over: mode
    // "hold"), then the start may be tried again.
    let holds = false;
    let state: string | null | undefined = null;
    for (let i = 0; i < 100 && !holds; i++) {
      await new Promise((r) => setTimeout(r, 250));
      const { data: status } = await api.GET("/api/v1/status");
      state = status?.controller.safety_state;
      holds = state === "IDLE" && status?.controller.mode === "hold";
    }
    await refreshReadiness();
    returning = false;
    if (holds) {
      refusal = null;
      resetMessage = null;
      phase = "idle";
      returnMessage = "The arm is back inside the patient's range: start the trial again.";
    } else {
      returnMessage = `The return has not ended holding in IDLE (station: ${state ?? "unknown"}).`;
    }
  }

  // A latched fault (a trip, the e-stop) blocks every start: the operator resets it (audited).
  const latched = $derived(
    phase !== "running" && phase !== "starting" &&
      (safety?.latched_fault === true || safety?.state === "FAULT" || safety?.state === "ESTOP"),
  );
  let resetReason = $state("");
  let resetting = $state(false);

  async function resetFault(event: SubmitEvent): Promise<void> {
    event.preventDefault();
    resetting = true;
    resetMessage = null;
    const { data, error: err } = await api.POST("/api/v1/status/reset-fault", { body: { reason: resetReason.trim() } });
    resetting = false;
    if (data === undefined || !data.accepted) {
      resetMessage = `The reset was refused: ${data ? data.reason : errorText(err)}`;
      return;
    }
    resetMessage = "The fault is reset (the station is OFF): start the trial again.";
    refusal = null;
    phase = "idle";
    await refreshReadiness();
  }

  async function abort(): Promise<void> {
    if (trialId === null) return;
    const { error: err, response } = await api.POST("/api/v1/trials/{trial_id}/abort", {
      params: { path: { trial_id: trialId } },
      body: { reason: abortReason.trim() || "stopped by the operator" },
    });
    if (!response.ok) error = `The abort was refused: ${errorText(err)}. Use the e-stop if the arm still moves.`;
  }

  /** Which start step a refusal names (from the server's words), for the start sequence. */
  const refusedAt = $derived.by(() => {
    const r = (refusal ?? "").toLowerCase();
    if (r === "") return -1;
    if (r.includes("dry-run")) return 1;
    if (r.includes("power")) return 3;
    if (r.includes("arm") && !r.includes("arm's pose")) return 4;
    if (r.includes("start") && r.includes("program")) return 5;
    if (r.includes("limit") || r.includes("program") || r.includes("link")) return 2;
    return 0;
  });

  function stepState(i: number): "done" | "doing" | "refused" | "todo" {
    if (phase === "running" || phase === "ended") return "done";
    if (phase === "starting") return i === 0 ? "doing" : "todo";
    if (phase === "refused") return i < refusedAt ? "done" : i === refusedAt ? "refused" : "todo";
    return "todo";
  }

  const ready = $derived(readiness?.ready === true);
  const pct = $derived(progress?.percent ?? 0);
  const ended = $derived(phase === "ended" ? st.trials.find((t) => t.id === trialId) ?? null : null);
</script>

<div class="cols">
  <section class="panel" aria-labelledby="run-h">
    <h2 id="run-h">Run</h2>
    <label for="run-protocol">Protocol</label>
    <select id="run-protocol" bind:value={protocolId} disabled={phase === "running" || phase === "starting"}>
      <option value="" disabled>choose a protocol…</option>
      {#each protocols as p (p.id)}<option value={p.id}>{p.name} v{p.version} — {p.duration_s.toFixed(1)} s</option>{/each}
    </select>
    {#if !protocolId}<p class="reason">Choose one here, or validate and dry-run it in the <a href={`#/sessions/${st.session.id}/protocol`}>protocol step</a>.</p>{/if}

    <h3>Readiness</h3>
    {#if readiness}
      <ul class="checks">
        <li class:ok={readiness.fit_recorded}>{readiness.fit_recorded ? "✓" : "✗"} fit recorded</li>
        <li class:ok={readiness.don_complete}>{readiness.don_complete ? "✓" : "✗"} don checklist complete</li>
        <li class:ok={readiness.controller_connected}>{readiness.controller_connected ? "✓" : "✗"} controller connected</li>
        <li class:ok={readiness.no_latched_fault}>{readiness.no_latched_fault ? "✓" : "✗"} no latched fault</li>
      </ul>
      {#if readiness.blocking.length}<p class="field-error">Blocked: {readiness.blocking.join("; ")}</p>{/if}
    {:else}
      <p>Checking…</p>
    {/if}
    <p>Station state: <strong>{progress?.safety_state ?? safety?.state ?? "unknown"}</strong>{safety && safety.faults.length ? ` (faults: ${safety.faults.join(", ")})` : ""}</p>

    <h3>Start sequence</h3>
    <ol class="sequence">
      {#each START_STEPS as s, i (s.key)}
        {@const state_ = stepState(i)}
        <li class={state_}>
          <span class="mark" aria-hidden="true">{state_ === "done" ? "✓" : state_ === "refused" ? "✗" : state_ === "doing" ? "…" : "○"}</span>
          <strong>{s.label}</strong> <span class="what">{s.what}</span> <span class="tag">{state_ === "todo" ? "" : state_}</span>
        </li>
      {/each}
    </ol>
    {#if refusal}<p role="alert" class="field-error refusal">The start was refused: {refusal}</p>{/if}
    {#if needsReturn || returning}
      <div class="return">
        <label for="return-reason">Why the arm is brought back (audited)</label>
        <input id="return-reason" bind:value={returnReason} />
        <button type="button" onclick={returnToRange} disabled={returning || !session.can("operator")}>{returning ? "Bringing the arm back…" : "Bring the arm back into range"}</button>
        <p class="reason">The controller powers on and slews the joints outside the range back at 0.1 rad/s. Watch the patient; the e-stop stops it.</p>
      </div>
    {/if}
    {#if latched}
      <form class="return" onsubmit={resetFault}>
        <p><strong>A fault is latched{safety?.faults.length ? `: ${safety.faults.join(", ")}` : ""}.</strong> No trial starts until it is reset.</p>
        <label for="reset-reason">Why the fault may be reset (audited)</label>
        <input id="reset-reason" bind:value={resetReason} required aria-describedby="hint-reset-reason" />
        <span id="hint-reset-reason" class="reason">At least 3 characters: the button waits for them.</span>
        <button type="submit" disabled={resetting || resetReason.trim().length < 3 || !session.can("operator")}>Reset the fault</button>
      </form>
    {/if}
    {#if resetMessage}<p role="status" class="facts">{resetMessage}</p>{/if}
    {#if returnMessage}<p role="status" class="facts">{returnMessage}</p>{/if}

    <p class="actions">
      <button class="primary" type="button" onclick={start}
        disabled={!ready || !protocol || closed || phase === "starting" || phase === "running" || !session.can("operator")}>
        {phase === "starting" ? "Starting…" : "Start the trial"}
      </button>
      {#if !session.can("operator")}<span class="reason">Needs the operator role.</span>{/if}
      {#if !ready && readiness}<span class="reason">Not ready: see above.</span>{/if}
    </p>

    {#if trialId && (phase === "running" || phase === "ended")}
      <h3>Progress</h3>
      <div class="progress">
        <label for="trial-progress">Trial progress: {pct.toFixed(0)} %</label>
        <progress id="trial-progress" max="100" value={pct}>{pct.toFixed(0)} %</progress>
        <p class="facts" aria-live="polite">
          {progress?.status ?? "running"} · block: {progress?.current_block || "—"} ·
          time left: {clock(progress?.time_left_s ?? 0)} · {progress?.samples_played ?? 0} / {progress?.n_samples ?? 0} samples
        </p>
      </div>
      {#if phase === "running"}
        <div class="abort">
          <label for="abort-reason">Abort reason</label>
          <input id="abort-reason" bind:value={abortReason} />
          <button type="button" class="danger" onclick={abort} disabled={!session.can("operator")}>Abort the trial</button>
        </div>
      {/if}
      {#if ended}
        <p role="status" class={`verdict ${ended.status === "completed" ? "good" : "bad"}`}>
          <strong>Trial {ended.run}: {ended.status}</strong> — {ended.reason}{ended.faults.length ? ` (faults: ${ended.faults.join(", ")})` : ""};
          {ended.samples_recorded ?? 0} samples recorded{ended.lost_samples ? `, ${ended.lost_samples} lost` : ""}.
        </p>
      {/if}
    {/if}
    {#if error}<p role="alert" class="field-error">{error}</p>{/if}

    {#if st.trials.length}
      <h3>Trials of this session</h3>
      <table>
        <thead><tr><th scope="col">Run</th><th scope="col">Protocol</th><th scope="col">Status</th><th scope="col">Duration</th></tr></thead>
        <tbody>
          {#each st.trials as t (t.id)}<tr><td>{t.run}</td><td>{t.protocol_name} v{t.protocol_version}</td><td>{t.status}</td><td>{t.duration_s.toFixed(1)} s</td></tr>{/each}
        </tbody>
      </table>
    {/if}
    <p><button type="button" onclick={onnext} disabled={phase === "running" || phase === "starting"}>Next: doff checklist</button></p>
  </section>

  <section class="panel live" aria-label="Live view">
    <LivePlots />
    <View3D trialId={phase === "ended" && trialId ? trialId : undefined} />
  </section>
</div>

<style>
  .cols { display: grid; grid-template-columns: minmax(20rem, 32rem) 1fr; gap: 1rem; align-items: start; }
  @media (max-width: 1000px) { .cols { grid-template-columns: 1fr; } }
  select { width: 100%; }
  h3 { font-size: 1rem; margin: 1rem 0 0.3rem; }
  .checks { list-style: none; padding: 0; margin: 0; }
  .checks li { color: #a4000f; }
  .checks li.ok { color: var(--ok); }
  .sequence { list-style: none; padding: 0; margin: 0; }
  .sequence li { padding: 0.2rem 0; }
  .sequence .mark { display: inline-block; width: 1.3rem; font-weight: 700; }
  .sequence .done .mark { color: var(--ok); }
  .sequence .refused { color: #a4000f; }
  .sequence .doing { color: var(--accent); }
  .what { color: var(--muted); font-size: 0.85rem; }
  .tag { font-size: 0.8rem; text-transform: uppercase; margin-left: 0.3rem; }
  .refusal { font-weight: 600; }
  .actions { display: flex; gap: 0.5rem; flex-wrap: wrap; align-items: center; }
  .reason { color: var(--muted); font-size: 0.9rem; }
  progress { width: 100%; height: 1.4rem; }
  .facts { margin: 0.2rem 0; font-variant-numeric: tabular-nums; }
  .return { border: 1px solid var(--alarm-medium); border-radius: 4px; padding: 0.4rem 0.6rem; margin: 0.4rem 0; }
  .return input { width: 100%; margin-bottom: 0.4rem; }
  .abort { display: flex; gap: 0.5rem; align-items: end; flex-wrap: wrap; }
  .abort label { width: 100%; }
  .abort input { flex: 1; }
  .danger { background: var(--alarm-high); color: #fff; border-color: var(--alarm-high); font-weight: 700; }
  .verdict { padding: 0.4rem 0.6rem; border-radius: 4px; border-left: 4px solid; }
  .verdict.good { background: #e6f3ea; border-color: var(--ok); }
  .verdict.bad { background: #fde7ea; border-color: var(--alarm-high); }
</style>
