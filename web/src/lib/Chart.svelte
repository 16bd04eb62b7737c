<script lang="ts">
  // A uPlot time-series chart: the one chart component of the console. `data` is uPlot's
  // aligned data ([x, y1, y2, ...], typed arrays or arrays); drag to zoom, double-click to
  // reset. Redraws when `data` changes (setData, no rebuild: cheap enough for live plots at
  // 60 frames/s); rebuilt only when `series` or the scale options change by value.
  import uPlot from "uplot";
  import "uplot/dist/uPlot.min.css";
  import { onDestroy, onMount } from "svelte";

  export interface SeriesSpec {
    label: string;
    stroke: string;
    dash?: number[];
    width?: number;
    /** Index of the y scale: 0 = left ("y"), 1 = right ("y2"). */
    axis?: 0 | 1;
  }

  interface Props {
    title: string;
    series: SeriesSpec[];
    data: uPlot.AlignedData;
    xLabel?: string;
    yLabel?: string;
    y2Label?: string;
    height?: number;
    /** Log-scaled x axis (frequency plots). */
    xLog?: boolean;
    /** Fixed y range [min, max]; default auto. */
    yRange?: [number, number];
    /** With an auto y range, the smallest span shown (a resting signal's sensor noise is not
     *  blown up to the full height of the plot). */
    yMinSpan?: number;
    /** Time axis in seconds without date formatting (default true). */
    plainX?: boolean;
    /** Horizontal lines drawn across the plot: limits and thresholds. */
    bands?: { value: number; color: string; label?: string }[];
    /** Called after every draw (the telemetry benchmark measures latency here). */
    ondraw?: () => void;
    /** Called when the x scale changes (a drag-zoom, a reset, new data): its new range. */
    onzoom?: (x0: number, x1: number) => void;
  }

  let {
    title,
    series,
    data,
    xLabel = "time (s)",
    yLabel = "",
    y2Label,
    height = 220,
    xLog = false,
    yRange,
    yMinSpan,
    plainX = true,
    bands = [],
    ondraw,
    onzoom,
  }: Props = $props();

  let host: HTMLDivElement;
  let plot: uPlot | null = null;
  let observer: ResizeObserver | null = null;

  function options(width: number): uPlot.Options {
    const hasY2 = series.some((s) => s.axis === 1);
    const axes: uPlot.Axis[] = [
      { label: xLabel, stroke: "#333" },
      { label: yLabel, stroke: "#333", scale: "y", size: 58 },
    ];
    if (hasY2) axes.push({ label: y2Label ?? "", stroke: "#333", scale: "y2", side: 1, grid: { show: false } });
    const scales: uPlot.Scales = {
      x: { time: !plainX, distr: xLog ? 3 : 1 },
      y: yRange
        ? { range: yRange }
        : yMinSpan
          ? {
              range: (_u: uPlot, lo: number, hi: number): uPlot.Range.MinMax => {
                if (!(hi - lo < yMinSpan)) return [lo, hi];
                const mid = (lo + hi) / 2;
                return [mid - yMinSpan / 2, mid + yMinSpan / 2];
              },
            }
          : {},
    };
    if (hasY2) scales.y2 = {};
    return {
      title,
      width,
      height,
      scales,
      axes,
      cursor: { drag: { x: true, y: false } },
      legend: { live: true },
      series: [
        { label: xLabel },
        ...series.map((s) => ({
          label: s.label,
          stroke: s.stroke,
          dash: s.dash,
          width: s.width ?? 1.5,
          scale: s.axis === 1 ? "y2" : "y",
          points: { show: false },
        })),
      ],
      hooks: {
        setScale: [
          (u: uPlot, key: string) => {
            const x = u.scales.x;
            if (key === "x" && x.min != null && x.max != null) onzoom?.(x.min, x.max);
          },
        ],
        draw: [
          (u: uPlot) => {
            if (bands.length > 0) {
              const ctx = u.ctx;
              ctx.save();
              for (const b of bands) {
                const y = u.valToPos(b.value, "y", true);
                if (!Number.isFinite(y)) continue;
                ctx.strokeStyle = b.color;
                ctx.setLineDash([6, 4]);
                ctx.lineWidth = 1.5;
                ctx.beginPath();
                ctx.moveTo(u.bbox.left, y);
                ctx.lineTo(u.bbox.left + u.bbox.width, y);
                ctx.stroke();
              }
              ctx.restore();
            }
            ondraw?.();
          },
        ],
      },
    };
  }

  function build(): void {
    plot?.destroy();
    plot = new uPlot(options(Math.max(200, host.clientWidth)), data, host);
  }

  /** What a rebuild depends on (series and scale options): compared by value, so a parent
   *  passing an equal new array (a live page re-rendering) does not rebuild the plot. */
  function buildKey(): string {
    return JSON.stringify([series, yRange ?? null, yMinSpan ?? null, xLabel, yLabel, y2Label ?? null, xLog, plainX, title, height]);
  }
  let builtKey = "";

  onMount(() => {
    builtKey = buildKey();
    build();
    observer = new ResizeObserver(() => {
      if (plot !== null) plot.setSize({ width: Math.max(200, host.clientWidth), height });
    });
    observer.observe(host);
  });

  $effect(() => {
    // rebuilt when the series (or its options) change, redrawn when only the data does
    const key = buildKey();
    if (plot !== null && key !== builtKey) {
      builtKey = key;
      build();
    }
  });

  $effect(() => {
    // bands are read by the draw hook: a change needs a redraw only
    void JSON.stringify(bands);
    // (uPlot cannot draw axes before it has data: an empty plot is left alone)
    if (plot !== null && plot.data[0].length > 0) plot.redraw(false, false);
  });

  $effect(() => {
    const d = data;
    if (plot !== null) plot.setData(d, yRange === undefined);
  });

  onDestroy(() => {
    observer?.disconnect();
    plot?.destroy();
    plot = null;
  });
</script>

<figure class="chart">
  <div bind:this={host} role="img" aria-label={title}></div>
</figure>

<style>
  .chart { margin: 0 0 0.75rem; min-width: 0; }
</style>
