<script lang="ts">
  // The recorded signals of a trial, per joint: torque reference and measured torque (and the
  // angle) of a torque trial, reference and measured angle of a position trial (as Fig. 13).
  // The whole trial comes min/max-decimated; a drag-zoom on a plot asks the server for that
  // window again, at full resolution when it holds few enough samples. Angles are shown in
  // degrees.
  import Chart from "../../lib/Chart.svelte";
  import { api, errorText, fieldErrors, type Schemas } from "../../lib/api";
  import FieldError from "../../lib/ui/FieldError.svelte";

  interface Props {
    trialId: string;
    mode: string;
    /** The joints to plot ("q1".."q4"). */
    joints: string[];
  }
  let { trialId, mode, joints }: Props = $props();

  const MAX_POINTS = 2000;
  const DEG = 180 / Math.PI;
  const torque = $derived(mode === "torque");
  const shown = $derived(torque ? joints : ["q1", "q2", "q3", "q4"]);
  const channels = $derived(
    shown.flatMap((j) => (torque ? [`tau_ref_${j}`, `tau_meas_${j}`, `q_${j}`] : [`ref_q_${j}`, `q_${j}`])),
  );

  let signals = $state<Schemas["TrialSignals"] | null>(null);
  let error = $state<string | null>(null);
  /** A refused window, at its field (query.t0_s, query.t1_s). */
  let windowErrors = $state<Record<string, string>>({});
  let loading = $state(false);
  let zoomed = $state(false);
  let fromS = $state(0);
  let toS = $state(0);
  let request = 0;

  async function load(window: [number, number] | null): Promise<void> {
    const mine = ++request;
    loading = true;
    const query: { channels: string; max_points: number; t0_s?: number; t1_s?: number } = {
      channels: channels.join(","),
      max_points: MAX_POINTS,
    };
    if (window !== null) {
      query.t0_s = window[0];
      query.t1_s = window[1];
    }
    const { data, error: err } = await api.GET("/api/v1/trials/{trial_id}/signals", {
      params: { path: { trial_id: trialId }, query },
    });
    if (mine !== request) return; // a newer window was asked for meanwhile
    loading = false;
    if (data === undefined) {
      const f = fieldErrors(err);
      const typed = window !== null && ("query.t0_s" in f || "query.t1_s" in f);
      windowErrors = typed ? f : {};
      error = typed ? null : errorText(err);
      return;
    }
    error = null;
    windowErrors = {};
    signals = data;
    zoomed = window !== null;
    fromS = Number(data.t0_s.toFixed(3));
    toS = Number(data.t1_s.toFixed(3));
  }

  /** The window typed in (the keyboard's way to zoom). */
  function showTyped(event: SubmitEvent): void {
    event.preventDefault();
    void load([fromS, toS]);
  }

  $effect(() => {
    void channels;
    void load(null);
  });

  /** A drag-zoom: ask for the window if what is shown is decimated (or a reset: ignore). */
  function onzoom(x0: number, x1: number): void {
    const s = signals;
    if (s === null || loading) return;
    const span = s.t1_s - s.t0_s;
    if (x1 - x0 >= 0.98 * span) return; // the data's own range: new data, or a reset
    if (!s.decimated) return; // already every sample: uPlot zooms by itself
    const lo = Math.max(0, x0);
    const hi = Math.min(s.duration_s, x1);
    if (hi > lo) void load([lo, hi]);
  }

  function values(name: string, scale = 1): (number | null)[] {
    const v = signals?.channels[name]?.values ?? [];
    return scale === 1 ? v : v.map((x) => (x === null ? null : x * scale));
  }

  const plots = $derived.by(() => {
    if (signals === null) return [];
    const t = signals.t_s;
    return shown.flatMap((j) => {
      const angle = {
        key: `angle-${j}`,
        title: `Angle ${j}`,
        yLabel: "angle (deg)",
        series: torque
          ? [{ label: `measured ${j} (deg)`, stroke: "#0b5cad" }]
          : [
              { label: `reference ${j} (deg)`, stroke: "#8a8f98", dash: [6, 3], width: 2 },
              { label: `measured ${j} (deg)`, stroke: "#0b5cad" },
            ],
        data: torque ? [t, values(`q_${j}`, DEG)] : [t, values(`ref_q_${j}`, DEG), values(`q_${j}`, DEG)],
      };
      if (!torque) return [angle];
      return [
        {
          key: `torque-${j}`,
          title: `Torque ${j}`,
          yLabel: "torque (N m)",
          series: [
            { label: `reference ${j} (N m)`, stroke: "#8a8f98", width: 2 },
            { label: `measured ${j} (N m)`, stroke: "#c2571a" },
          ],
          data: [t, values(`tau_ref_${j}`), values(`tau_meas_${j}`)],
        },
        angle,
      ];
    });
  });
</script>

<div class="toolbar">
  <p class="window" aria-live="polite">
    {#if signals === null}
      {loading ? "Loading the signals…" : ""}
    {:else if signals.decimated}
      {zoomed ? "Window" : "Whole trial"} {signals.t0_s.toFixed(2)}–{signals.t1_s.toFixed(2)} s:
      {signals.rows_total} samples, min/max-decimated to {signals.t_s.length} points per channel.
      Drag across a plot to zoom in.
    {:else}
      {zoomed ? "Window" : "Whole trial"} {signals.t0_s.toFixed(3)}–{signals.t1_s.toFixed(3)} s at full resolution
      ({signals.rows_total} samples).
    {/if}
  </p>
  <button type="button" onclick={() => void load(null)} disabled={!zoomed || loading}>Show the whole trial</button>
</div>
<form class="typed" onsubmit={showTyped}>
  <div>
    <label for="signals-from">From (s)</label>
    <input id="signals-from" type="number" step="0.001" min="0" bind:value={fromS}
      aria-invalid={windowErrors["query.t0_s"] ? "true" : undefined}
      aria-describedby={windowErrors["query.t0_s"] ? "err-signals-from" : undefined} />
    <FieldError id="signals-from" errors={windowErrors} field="query.t0_s" />
  </div>
  <div>
    <label for="signals-to">To (s)</label>
    <input id="signals-to" type="number" step="0.001" min="0" bind:value={toS}
      aria-invalid={windowErrors["query.t1_s"] ? "true" : undefined}
      aria-describedby={windowErrors["query.t1_s"] ? "err-signals-to" : undefined} />
    <FieldError id="signals-to" errors={windowErrors} field="query.t1_s" />
  </div>
  <button type="submit" disabled={loading}>Show this window</button>
</form>
{#if error !== null}
  <p role="alert" class="field-error">Could not load the signals: {error}</p>
{/if}
{#if signals !== null}
  <div class="plots">
    {#each plots as p (p.key)}
      <Chart title={p.title} series={p.series} data={p.data as [number[], ...(number | null)[][]]} yLabel={p.yLabel} height={190} {onzoom} />
    {/each}
  </div>
{/if}

<style>
  .toolbar { display: flex; gap: 1rem; align-items: center; justify-content: space-between; flex-wrap: wrap; }
  .typed { display: flex; gap: 0.75rem; align-items: flex-start; margin: 0 0 0.5rem; }
  .typed button { margin-top: 1.5rem; }
  .typed :global(.field-error) { max-width: 16rem; }
  .typed input { width: 8rem; }
  .window { margin: 0.3rem 0; color: var(--muted); font-size: 0.92rem; }
</style>
