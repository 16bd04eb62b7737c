<script lang="ts">
  // Live plots from the telemetry stream: reference vs measured angle (deg) and torque (N m) per
  // joint, the last `windowS` seconds, redrawn on animation frames that brought new samples
  // (30 per second, the rate asked for; fewer when the page cannot keep up). Each joint keeps a
  // ring of its four channels (q, ref_q, tau_meas, tau_ref: the controller's names,
  // controller/control/station.py); a window is min/max-decimated to the chart's pixel width
  // and handed straight to the strip charts (LiveChart.svelte: no reactive state per frame).
  // The patient's limits in force are drawn as dashed lines.
  import { onDestroy, onMount } from "svelte";
  import LiveChart, { type LiveSeries } from "./LiveChart.svelte";
  import { RingBuffer } from "./ringbuffer";
  import type { HelloMessage, SampleFrame } from "./stream";
  import { telemetry } from "./telemetry.svelte";

  interface Props {
    /** Joints to plot, 1-4 (default all). */
    joints?: number[];
    /** Seconds of history shown (default 10). */
    windowS?: number;
  }
  let { joints = [1, 2, 3, 4], windowS = 10 }: Props = $props();

  const JOINT_TITLE: Record<number, string> = {
    1: "q1 shoulder abduction",
    2: "q2 shoulder flexion",
    3: "q3 shoulder rotation",
    4: "q4 elbow flexion",
  };
  const RAD_TO_DEG = 180 / Math.PI;
  const ANGLE_SERIES: LiveSeries[] = [
    { label: "reference (deg)", stroke: "#d46a00", dash: [6, 4], width: 1.5 },
    { label: "measured (deg)", stroke: "#0b5cad", width: 1.8 },
  ];
  const TORQUE_SERIES: LiveSeries[] = [
    { label: "reference (N m)", stroke: "#d46a00", dash: [6, 4], width: 1.5 },
    { label: "measured (N m)", stroke: "#17713a", width: 1.8 },
  ];

  function channelsOf(j: number): string[] {
    return [`q_q${j}`, `ref_q_q${j}`, `tau_meas_q${j}`, `tau_ref_q${j}`];
  }

  const valid = $derived(joints.filter((j) => Number.isInteger(j) && j >= 1 && j <= 4));
  let rings: Map<number, RingBuffer> = new Map();
  let helloSeen: HelloMessage | null = null;
  let dirty = false;
  let newest: { epoch: number; t: number } | null = null;
  let raf = 0; // a requested animation frame (0: none)
  let unsubscribe: (() => void) | null = null;
  let width = $state(600);
  const angleCharts: Record<number, LiveChart> = {};
  const torqueCharts: Record<number, LiveChart> = {};

  function makeRings(hello: HelloMessage): void {
    const rate = hello.rate_hz > 0 ? hello.rate_hz : 1000;
    const cap = Math.ceil((windowS + 2) * rate);
    const names = hello.channels.map((c) => c.name);
    rings = new Map();
    for (const j of valid) {
      const r = new RingBuffer(channelsOf(j), cap);
      r.setChannels(names);
      rings.set(j, r);
    }
    helloSeen = hello;
  }

  function onFrame(frame: SampleFrame, hello: HelloMessage): void {
    if (hello !== helloSeen) makeRings(hello);
    for (const r of rings.values()) r.push(frame);
    if (frame.n > 0) {
      newest = { epoch: frame.epochUnixS, t: frame.t[frame.n - 1] };
      dirty = true;
      schedule();
    }
  }

  /** 30 redraws per second (the brief's rate; a small margin under 33.3 ms so a 60 Hz display's
   *  every other frame qualifies), and no more often than keeps the drawing under a quarter of
   *  the main thread: on a busy machine the plots slow down, the stream's messages (the
   *  banner's state) and a STOP click do not queue behind them. An animation frame is asked
   *  for only when new samples wait to be drawn (an idle page renders no frames), and only the
   *  charts on screen are drawn (a chart scrolled out of view catches up when it returns). */
  const MIN_DRAW_MS = 30;
  const DRAW_SHARE = 0.25;
  const LAG_YIELD_S = 0.2;
  let lastDraw = -Infinity;
  let drawCostMs = 0;
  let timer: ReturnType<typeof setTimeout> | null = null;
  let destroyed = false;

  function schedule(): void {
    if (raf !== 0 || timer !== null || destroyed) return;
    // frames arriving late mean the main thread is short of time (the paint of the charts is
    // mostly outside JS, so it is not in drawCostMs): yield to the stream, 2 redraws/s at most
    const lagging = telemetry.arrivalLagS > LAG_YIELD_S;
    const gap = lagging ? 500 : Math.max(MIN_DRAW_MS, drawCostMs / DRAW_SHARE);
    const wait = lastDraw + gap - performance.now();
    if (wait <= 0) raf = requestAnimationFrame(draw);
    else
      timer = setTimeout(() => {
        timer = null;
        schedule();
      }, wait);
  }

  function draw(): void {
    raf = 0;
    if (!dirty) return;
    const t0 = performance.now();
    lastDraw = t0;
    dirty = false;
    const points = Math.max(100, Math.floor(width >= 900 ? width / 2 : width)); // one chart's pixel width
    let painted = false;
    for (const [j, r] of rings) {
      const a = angleCharts[j];
      const tq = torqueCharts[j];
      const wantA = a?.onScreen() ?? false;
      const wantT = tq?.onScreen() ?? false;
      if (!wantA && !wantT) continue;
      const [x, q, rq, tm, tr] = r.window(windowS, points, [RAD_TO_DEG, RAD_TO_DEG, 1, 1]);
      if (wantA) a.draw(x, [rq, q]);
      if (wantT) tq.draw(x, [tr, tm]);
      painted = true;
    }
    // the end-to-end latency of what the page shows (none when no chart is on screen)
    if (painted && newest !== null) telemetry.markDrawn(newest.epoch, newest.t);
    drawCostMs = 0.7 * drawCostMs + 0.3 * (performance.now() - t0);
  }

  /** A chart came into view: draw it now, not at the next frame. */
  function shown(): void {
    dirty = true;
    schedule();
  }

  onMount(() => {
    const wanted = valid.flatMap(channelsOf);
    unsubscribe = telemetry.onFrame(onFrame, { channels: wanted, maxRows: null });
  });
  onDestroy(() => {
    destroyed = true;
    unsubscribe?.();
    if (raf !== 0) cancelAnimationFrame(raf);
    if (timer !== null) clearTimeout(timer);
  });

  const limits = $derived(telemetry.state?.limits ?? null);
  function angleBands(j: number): { value: number; color: string }[] {
    if (limits === null) return [];
    return [
      { value: limits.q_min_deg[j - 1], color: "#c4001a" },
      { value: limits.q_max_deg[j - 1], color: "#c4001a" },
    ];
  }
  function torqueBands(j: number): { value: number; color: string }[] {
    if (limits === null) return [];
    return [
      { value: limits.tau_max_nm[j - 1], color: "#c4001a" },
      { value: -limits.tau_max_nm[j - 1], color: "#c4001a" },
    ];
  }
  const noChannels = $derived(telemetry.hello !== null && telemetry.hello.channels.length === 0);
</script>

<section class="live" aria-label="Live plots">
  {#if !telemetry.connected}
    <p class="note" role="status">No live data: connection to the console lost. Reconnecting…</p>
  {:else if noChannels}
    <p class="note" role="status">No controller attached: nothing to plot.</p>
  {/if}
  <div class="grid" bind:clientWidth={width}>
    {#each valid as j (j)}
      <div class="joint">
        <LiveChart
          bind:this={angleCharts[j]}
          title={`${JOINT_TITLE[j]}: angle`}
          series={ANGLE_SERIES}
          {windowS}
          yLabel="angle (deg)"
          yMinSpan={2}
          height={180}
          bands={angleBands(j)}
          onshow={shown}
        />
      </div>
      <div class="joint">
        <LiveChart
          bind:this={torqueCharts[j]}
          title={`${JOINT_TITLE[j]}: torque`}
          series={TORQUE_SERIES}
          {windowS}
          yLabel="torque (N m)"
          yMinSpan={1}
          height={180}
          bands={torqueBands(j)}
          onshow={shown}
        />
      </div>
    {/each}
  </div>
</section>

<style>
  .grid { display: grid; grid-template-columns: repeat(2, minmax(0, 1fr)); gap: 0 1rem; }
  .note { background: #fff4c2; padding: 0.4rem 0.6rem; border-radius: 4px; }
  @media (max-width: 900px) { .grid { grid-template-columns: 1fr; } }
</style>
