<script lang="ts">
  // A strip chart for live telemetry: the last `windowS` seconds ending at the newest sample,
  // on a time axis relative to it ("-10 … 0 s", as a bedside monitor shows it). Drawn on two
  // stacked canvases: the frame (title, grid, axes, tick labels, the limit lines) is painted
  // only when the size, the y range or the limits change, and each live redraw clears and
  // strokes only the traces. The y range follows the data with hysteresis (it grows at once
  // when a trace leaves it and shrinks only when the traces use under a third of it), so the
  // frame is rarely repainted. This is what keeps ten open dashboards cheap on a small station
  // PC with software rendering (docs/console.md); uPlot (Chart.svelte) stays the chart for
  // everything that is zoomed and read closely (results, previews).
  import { onDestroy, onMount } from "svelte";
  import { extent, nextRange, niceStep } from "./livescale";

  export interface LiveSeries {
    label: string;
    stroke: string;
    dash?: number[];
    width?: number;
  }

  interface Props {
    title: string;
    series: LiveSeries[];
    /** Seconds shown, ending at the newest sample. */
    windowS: number;
    yLabel: string;
    height?: number;
    /** The smallest y span shown (a resting signal's noise is not blown up to full height). */
    yMinSpan?: number;
    /** Horizontal lines across the plot: limits in force (drawn when inside the y range). */
    bands?: { value: number; color: string }[];
    /** Called when the chart scrolls into view (its owner then draws it at once). */
    onshow?: () => void;
  }
  let { title, series, windowS, yLabel, height = 180, yMinSpan = 1, bands = [], onshow }: Props = $props();

  const M_LEFT = 60;
  const M_RIGHT = 10;
  const M_TOP = 24;
  const M_BOTTOM = 36;

  let host: HTMLDivElement;
  let back: HTMLCanvasElement;
  let front: HTMLCanvasElement;
  let width = 0;
  let dpr = 1;
  let yMin = NaN;
  let yMax = NaN;
  let observer: ResizeObserver | null = null;
  let seen: IntersectionObserver | null = null;
  let visible = true; // until the first intersection report
  let lastX: Float64Array | null = null;
  let lastYs: Float64Array[] = [];

  function plotW(): number {
    return Math.max(10, width - M_LEFT - M_RIGHT);
  }
  function plotH(): number {
    return Math.max(10, height - M_TOP - M_BOTTOM);
  }
  function yPix(v: number): number {
    return M_TOP + (1 - (v - yMin) / (yMax - yMin)) * plotH();
  }

  function resize(): void {
    const w = Math.max(200, Math.floor(host.clientWidth));
    const r = window.devicePixelRatio || 1;
    if (w === width && r === dpr) return;
    width = w;
    dpr = r;
    for (const c of [back, front]) {
      c.width = Math.round(w * r);
      c.height = Math.round(height * r);
    }
    paintFrame();
    if (lastX !== null) paintTraces(lastX, lastYs);
  }

  /** The frame: title, grid, ticks, axis labels, limit lines. */
  function paintFrame(): void {
    const ctx = back.getContext("2d");
    if (ctx === null || width === 0) return;
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, width, height);
    const pw = plotW();
    const ph = plotH();
    ctx.fillStyle = "#1a1a1a";
    ctx.font = "bold 13px system-ui, sans-serif";
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    ctx.fillText(title, M_LEFT + pw / 2, 4);
    ctx.font = "11px system-ui, sans-serif";
    ctx.strokeStyle = "#e2e2e2";
    ctx.lineWidth = 1;
    // time grid: every niceStep seconds back from the newest sample (0)
    const xs = niceStep(windowS, 5);
    ctx.fillStyle = "#333";
    ctx.textBaseline = "top";
    for (let t = 0; t <= windowS + 1e-9; t += xs) {
      const x = Math.round(M_LEFT + pw * (1 - t / windowS)) + 0.5;
      ctx.beginPath();
      ctx.moveTo(x, M_TOP);
      ctx.lineTo(x, M_TOP + ph);
      ctx.stroke();
      ctx.fillText(t === 0 ? "0" : `−${+t.toFixed(3)}`, x, M_TOP + ph + 4);
    }
    ctx.fillText("time before the newest sample (s)", M_LEFT + pw / 2, M_TOP + ph + 20);
    if (Number.isFinite(yMin) && Number.isFinite(yMax)) {
      const ys = niceStep(yMax - yMin, 4);
      ctx.textAlign = "right";
      ctx.textBaseline = "middle";
      const digits = Math.max(0, -Math.floor(Math.log10(ys)));
      for (let v = Math.ceil(yMin / ys) * ys; v <= yMax + 1e-9 * ys; v += ys) {
        const y = Math.round(yPix(v)) + 0.5;
        ctx.beginPath();
        ctx.moveTo(M_LEFT, y);
        ctx.lineTo(M_LEFT + pw, y);
        ctx.stroke();
        ctx.fillText((Math.abs(v) < ys / 1e6 ? 0 : v).toFixed(digits), M_LEFT - 6, y);
      }
      for (const b of bands) {
        if (!(b.value >= yMin && b.value <= yMax)) continue;
        const y = Math.round(yPix(b.value)) + 0.5;
        ctx.strokeStyle = b.color;
        ctx.lineWidth = 1.5;
        ctx.setLineDash([6, 4]);
        ctx.beginPath();
        ctx.moveTo(M_LEFT, y);
        ctx.lineTo(M_LEFT + pw, y);
        ctx.stroke();
        ctx.setLineDash([]);
      }
    }
    ctx.strokeStyle = "#333";
    ctx.lineWidth = 1;
    ctx.strokeRect(M_LEFT + 0.5, M_TOP + 0.5, pw - 1, ph - 1);
    ctx.save();
    ctx.translate(14, M_TOP + ph / 2);
    ctx.rotate(-Math.PI / 2);
    ctx.textAlign = "center";
    ctx.textBaseline = "middle";
    ctx.fillText(yLabel, 0, 0);
    ctx.restore();
  }

  /** Fit the y range to the traces with hysteresis; true when it changed. */
  function fitRange(ys: Float64Array[]): boolean {
    const [lo, hi] = extent(ys);
    const next = nextRange(lo, hi, [yMin, yMax], yMinSpan);
    if (next === null) return false;
    [yMin, yMax] = next;
    return true;
  }

  function paintTraces(x: Float64Array, ys: Float64Array[]): void {
    const ctx = front.getContext("2d");
    if (ctx === null || width === 0) return;
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    const pw = plotW();
    const ph = plotH();
    ctx.clearRect(M_LEFT, M_TOP, pw, ph);
    const n = x.length;
    if (n === 0 || !Number.isFinite(yMin)) return;
    ctx.save();
    ctx.beginPath();
    ctx.rect(M_LEFT, M_TOP, pw, ph);
    ctx.clip();
    const tEnd = x[n - 1];
    const kx = pw / windowS;
    const x0 = M_LEFT + pw - tEnd * kx;
    const ky = ph / (yMax - yMin);
    const y0 = M_TOP + ph + yMin * ky;
    series.forEach((s, k) => {
      const y = ys[k];
      if (y === undefined) return;
      ctx.strokeStyle = s.stroke;
      ctx.lineWidth = s.width ?? 1.5;
      ctx.setLineDash(s.dash ?? []);
      ctx.beginPath();
      let pen = false;
      for (let i = 0; i < n; i++) {
        const v = y[i];
        if (v !== v) {
          pen = false; // NaN: a gap
          continue;
        }
        const px = x0 + x[i] * kx;
        const py = y0 - v * ky;
        if (pen) ctx.lineTo(px, py);
        else ctx.moveTo(px, py);
        pen = true;
      }
      ctx.stroke();
    });
    ctx.restore();
  }

  /** Redraw with a new window: x (s) and one array per series, as RingBuffer.window gives. */
  export function draw(x: Float64Array, ys: Float64Array[]): void {
    lastX = x;
    lastYs = ys;
    if (width === 0) return;
    if (fitRange(ys)) paintFrame();
    paintTraces(x, ys);
  }

  /** The chart is (at least partly) in the viewport: only then is a live redraw worth it. */
  export function onScreen(): boolean {
    return visible;
  }

  onMount(() => {
    resize();
    observer = new ResizeObserver(() => resize());
    observer.observe(host);
    seen = new IntersectionObserver((entries) => {
      const now = entries[entries.length - 1].isIntersecting;
      if (now && !visible) onshow?.();
      visible = now;
    });
    seen.observe(host);
  });
  onDestroy(() => {
    observer?.disconnect();
    seen?.disconnect();
  });

  let bandsKey = "";
  $effect(() => {
    // the limits arrive with every state message (10 Hz): repaint the frame only on a change
    const key = JSON.stringify(bands);
    if (key !== bandsKey) {
      bandsKey = key;
      paintFrame();
    }
  });
</script>

<figure class="live-chart">
  <div class="canvases" bind:this={host} role="img" aria-label={title} style:height={`${height}px`}>
    <canvas bind:this={back} class="layer" style:height={`${height}px`}></canvas>
    <canvas bind:this={front} class="layer" style:height={`${height}px`}></canvas>
  </div>
  <figcaption class="legend">
    {#each series as s (s.label)}
      <span class="key"><span class="swatch" class:dashed={s.dash !== undefined && s.dash.length > 0} style:border-color={s.stroke}></span>{s.label}</span>
    {/each}
  </figcaption>
</figure>

<style>
  .live-chart { margin: 0 0 0.75rem; min-width: 0; }
  .canvases { position: relative; width: 100%; }
  .layer { position: absolute; left: 0; top: 0; width: 100%; }
  .legend { display: flex; gap: 1rem; justify-content: center; font-size: 0.8rem; color: #333; }
  .key { display: inline-flex; align-items: center; gap: 0.35rem; }
  .swatch { display: inline-block; width: 1.6rem; border-top: 2px solid; }
  .swatch.dashed { border-top-style: dashed; }
</style>
