<script lang="ts">
  // Step 4: the protocol. Pick a version from the library, validate it against this session's
  // patient limits (`POST /protocols/validate?session_id=`), dry-run it in the simulator with
  // the patient's arm (`POST /protocols/{id}/dry-run`): the predicted peaks per joint, and a plot
  // of the protocol's reference angle against the patient's limits and the predicted extremes.
  import Chart from "../../lib/Chart.svelte";
  import { api, errorText, type Schemas } from "../../lib/api";
  import { session } from "../../lib/session.svelte";
  import { route } from "../../lib/router.svelte";
  import { movedJoints, referenceDeg } from "./reference";
  import type { SessionState } from "./steps";

  interface Props {
    st: SessionState;
    onnext: (protocolId: string) => void;
  }
  let { st, onnext }: Props = $props();

  let protocols = $state<Schemas["ProtocolPublic"][]>([]);
  let chosenId = $state("");
  let fit = $state<Schemas["FitPublic"] | null>(null);
  let validation = $state<Schemas["ValidationPublic"] | null>(null);
  let dry = $state<Schemas["DryRunPublic"] | null>(null);
  let error = $state<string | null>(null);
  let busy = $state<"" | "validate" | "dry-run">("");

  const chosen = $derived(protocols.find((p) => p.id === chosenId) ?? null);

  $effect(() => {
    void api.GET("/api/v1/protocols", { params: { query: { limit: 200 } } }).then(({ data }) => {
      protocols = data?.data ?? [];
      const fromUrl = new URLSearchParams(route.path.split("?")[1] ?? "").get("protocol");
      const last = st.trials.at(-1)?.protocol_id;
      const pick = [fromUrl, last].find((x) => x && protocols.some((p) => p.id === x));
      if (pick) chosenId = pick;
    });
    if (st.session.readiness.fit_recorded) void api.GET("/api/v1/sessions/{session_id}/fit", { params: { path: { session_id: st.session.id } } }).then(({ data }) => {
      fit = data ?? null;
    });
  });

  function choose(): void {
    validation = null;
    dry = null;
    error = null;
  }

  async function validate(): Promise<void> {
    if (!chosen) return;
    busy = "validate";
    error = null;
    const { data, error: err } = await api.POST("/api/v1/protocols/validate", {
      params: { query: { session_id: st.session.id } },
      body: chosen.body,
    });
    busy = "";
    if (data === undefined) {
      error = errorText(err);
      const problems = (err as { detail?: unknown } | undefined)?.detail;
      if (Array.isArray(problems) && problems.every((p) => typeof p === "object" && p !== null && "allowed" in p)) {
        validation = { valid: false, against: `session ${st.session.id}`, duration_s: null, kind: null, problems: problems as Schemas["ProtocolProblem"][] };
      }
      return;
    }
    validation = data;
  }

  async function dryRun(): Promise<void> {
    if (!chosen) return;
    busy = "dry-run";
    error = null;
    const { data, error: err } = await api.POST("/api/v1/protocols/{protocol_id}/dry-run", {
      params: { path: { protocol_id: chosen.id } },
      body: { session_id: st.session.id, seed: 0 },
    });
    busy = "";
    if (data === undefined) {
      error = errorText(err);
      return;
    }
    dry = data;
  }

  const plots = $derived.by(() => {
    if (!chosen || !dry) return [];
    const joints = movedJoints(chosen.body.blocks);
    return joints.map((j) => {
      const lim = fit?.settings.joint_limits[j];
      const pj = dry?.joints[j];
      const ref = referenceDeg(chosen.body, j);
      const T = dry?.duration_s ?? 1;
      const t = ref ? ref.t : [0, T];
      const q = ref ? ref.q : [NaN, NaN];
      const lo = t.map(() => pj?.min_angle_deg ?? NaN);
      const hi = t.map(() => pj?.max_angle_deg ?? NaN);
      const values = [...q, pj?.min_angle_deg ?? 0, pj?.max_angle_deg ?? 0, lim?.min_deg ?? 0, lim?.max_deg ?? 0].filter(Number.isFinite);
      const yRange: [number, number] = [Math.min(...values) - 5, Math.max(...values) + 5];
      return {
        joint: j,
        label: lim ? `${lim.label} (${lim.joint})` : `q${j + 1}`,
        lim,
        pj,
        hasRef: ref !== null,
        data: [t, q, lo, hi] as [number[], number[], number[], number[]],
        yRange,
        bands: lim ? [
          { value: lim.min_deg, color: "#c4001a", label: "patient min" },
          { value: lim.max_deg, color: "#c4001a", label: "patient max" },
        ] : [],
      };
    });
  });

  const series = [
    { label: "reference (deg)", stroke: "#0b5cad", width: 2 },
    { label: "predicted min (deg)", stroke: "#6b3fa0", dash: [2, 3] },
    { label: "predicted max (deg)", stroke: "#6b3fa0", dash: [2, 3] },
  ];
  const canUse = $derived(validation?.valid === true && dry !== null && !dry.would_trip);
</script>

<section class="panel" aria-labelledby="proto-h">
  <h2 id="proto-h">Protocol</h2>
  {#if !session.can("operator")}<p class="reason">Validating and dry-running need the operator role.</p>{/if}
  <label for="proto-pick">Protocol version</label>
  <select id="proto-pick" bind:value={chosenId} onchange={choose}>
    <option value="" disabled>choose a protocol…</option>
    {#each protocols as p (p.id)}
      <option value={p.id}>{p.name} v{p.version} — {p.kind}, {p.duration_s.toFixed(1)} s{p.builtin ? " (built-in)" : ""}</option>
    {/each}
  </select>
  {#if chosen}
    <p class="desc">{chosen.description || "No description."} {chosen.body.blocks.length} block{chosen.body.blocks.length === 1 ? "" : "s"}: {chosen.body.blocks.map((b) => b.label || b.kind).join(", ")}.</p>
  {/if}
  <p class="actions">
    <button type="button" onclick={validate} disabled={!chosen || busy !== "" || !session.can("operator")}>{busy === "validate" ? "Validating…" : "Validate against the patient"}</button>
    <button type="button" onclick={dryRun} disabled={!chosen || busy !== "" || !session.can("operator")}>{busy === "dry-run" ? "Dry-running…" : "Dry-run in the simulator"}</button>
  </p>
  {#if error}<p role="alert" class="field-error">{error}</p>{/if}

  {#if validation}
    <div class={`verdict ${validation.valid ? "good" : "bad"}`} role="status">
      <strong>{validation.valid ? "✓ Valid" : "✗ Not valid"}</strong> against {validation.against}{validation.duration_s !== null ? `; ${validation.duration_s.toFixed(1)} s` : ""}.
      {#if validation.problems.length > 0}
        <ul>
          {#each validation.problems as pr, i (i)}<li><code>{pr.field}</code> = {JSON.stringify(pr.value)}: {pr.message} (allowed: {pr.allowed})</li>{/each}
        </ul>
      {/if}
    </div>
  {/if}

  {#if dry}
    <div class={`verdict ${dry.would_trip ? "bad" : "good"}`} role="status">
      <strong>{dry.would_trip ? "✗ The dry-run predicts a safety trip" : dry.completed ? "✓ The dry-run completed without a trip" : "The dry-run did not complete"}</strong>
      ({dry.simulated_s.toFixed(1)} s simulated in {dry.wall_time_s.toFixed(1)} s; power limit {dry.power_limit_w} W).
      {#if dry.trip}<pre class="trip">{JSON.stringify(dry.trip, null, 1)}</pre>{/if}
      {#if dry.warnings.length}<ul>{#each dry.warnings as w, i (i)}<li>{w}</li>{/each}</ul>{/if}
    </div>
    <h3>Predicted peaks</h3>
    <div class="scroll">
      <table>
        <thead><tr><th scope="col">Joint</th><th scope="col">Peak torque (N m)</th><th scope="col">Limit (N m)</th><th scope="col">Peak velocity (deg/s)</th><th scope="col">Peak power (W)</th><th scope="col">Angle range (deg)</th><th scope="col">ROM used</th><th scope="col">Closest to limit (deg)</th></tr></thead>
        <tbody>
          {#each dry.joints as j (j.joint)}
            <tr class:near={j.closest_to_limit_deg < 5}>
              <th scope="row">{j.joint}</th><td>{j.peak_torque_nm.toFixed(2)}</td><td>{j.torque_limit_nm.toFixed(1)}</td><td>{j.peak_velocity_deg_s.toFixed(1)}</td>
              <td>{j.peak_power_w.toFixed(2)}</td><td>{j.min_angle_deg.toFixed(1)} … {j.max_angle_deg.toFixed(1)}</td><td>{j.rom_use_pct.toFixed(0)} %</td>
              <td>{j.closest_to_limit_deg.toFixed(1)}{j.closest_to_limit_deg < 5 ? " (near)" : ""}</td>
            </tr>
          {/each}
        </tbody>
      </table>
    </div>
    {#each plots as p (p.joint)}
      <figure class="plot">
        <Chart title={`${p.label}: predicted trajectory and the patient's limits`} {series} data={p.data} yLabel="angle (deg)" yRange={p.yRange} bands={p.bands} height={240} />
        <figcaption>
          {p.hasRef ? "Solid: the protocol's reference angle from the start pose." : "A torque protocol has no angle reference: the dry-run's predicted extremes are shown."}
          Dotted purple: the dry-run's predicted min and max ({p.pj?.min_angle_deg.toFixed(1)} … {p.pj?.max_angle_deg.toFixed(1)}°).
          {#if p.lim}Dashed red: the patient's limits ({p.lim.min_deg.toFixed(1)} … {p.lim.max_deg.toFixed(1)}°).{/if}
        </figcaption>
      </figure>
    {/each}
  {/if}

  <p class="actions">
    <button class="primary" type="button" onclick={() => chosen && onnext(chosen.id)} disabled={!canUse}>Next: run this protocol</button>
    {#if !canUse}<span class="reason">Validate and dry-run it first (valid, no predicted trip).</span>{/if}
  </p>
</section>

<style>
  select { width: 100%; max-width: 40rem; }
  .desc { color: var(--muted); }
  .actions { display: flex; gap: 0.5rem; flex-wrap: wrap; align-items: center; }
  .reason { color: var(--muted); font-size: 0.9rem; }
  .verdict { padding: 0.4rem 0.6rem; border-radius: 4px; margin: 0.5rem 0; border-left: 4px solid; }
  .verdict.good { background: #e6f3ea; border-color: var(--ok); }
  .verdict.bad { background: #fde7ea; border-color: var(--alarm-high); }
  .trip { white-space: pre-wrap; font-size: 0.85rem; }
  .scroll { overflow-x: auto; }
  tr.near td { font-weight: 700; }
  h3 { font-size: 1rem; margin: 1rem 0 0.3rem; }
  .plot { margin: 1rem 0 0; }
  figcaption { font-size: 0.9rem; color: var(--muted); }
</style>
