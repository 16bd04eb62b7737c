<script lang="ts">
  // One estimated torque frequency response as a Bode diagram with its coherence (Fig. 12 of
  // the paper): gain (dB) with the -3 dB line and bandwidth, phase (deg) with the -90 deg line
  // and bandwidth, coherence 0..1, all against frequency on a logarithmic axis.
  import Chart from "../../lib/Chart.svelte";
  import type { Schemas } from "../../lib/api";
  import { markFrequency, phaseRange } from "./frf";

  interface Props {
    frf: Schemas["FrequencyResponsePublic"];
  }
  let { frf }: Props = $props();

  const hz = (v: number | null): string => (v === null ? "not reached" : `${v.toFixed(1)} Hz`);
  const title = $derived(`${frf.joint}: ${frf.label}, ±${frf.amplitude_nm} N m`);

  const gain = $derived.by(() => {
    const lo = Math.min(...frf.gain_db);
    const hi = Math.max(...frf.gain_db);
    const m = markFrequency(frf.freqs_hz, [frf.gain_db], frf.bandwidth_3db_hz, lo, hi);
    return { data: [m.x, m.ys[0], m.marker] as [number[], number[], (number | null)[]] };
  });
  const gainSeries = $derived([
    { label: "gain (dB)", stroke: "#0b5cad", width: 2 },
    { label: `−3 dB bandwidth ${hz(frf.bandwidth_3db_hz)}`, stroke: "#c4001a", dash: [4, 3] },
  ]);
  const phase = $derived.by(() => {
    const range = phaseRange(frf.phase_deg);
    const m = markFrequency(frf.freqs_hz, [frf.phase_deg], frf.bandwidth_90deg_hz, range[0], range[1]);
    return { range, data: [m.x, m.ys[0], m.marker] as [number[], number[], (number | null)[]] };
  });
  const phaseSeries = $derived([
    { label: "phase (deg)", stroke: "#17713a", width: 2 },
    { label: `−90° bandwidth ${hz(frf.bandwidth_90deg_hz)}`, stroke: "#c4001a", dash: [4, 3] },
  ]);
  const coherenceData = $derived([frf.freqs_hz, frf.coherence] as [number[], number[]]);
  const coherenceSeries = [{ label: "coherence", stroke: "#7a3e9d", width: 2 }];
  const gainBands = [{ value: -3, color: "#8a8f98", label: "−3 dB" }];
  const phaseBands = [{ value: -90, color: "#8a8f98", label: "−90°" }];
  const coherenceRange: [number, number] = [0, 1.05];
</script>

<article class="frf panel" aria-label={`Frequency response of ${frf.joint}`}>
  <h3>{title}</h3>
  <p class="facts">
    −3 dB bandwidth <strong>{hz(frf.bandwidth_3db_hz)}</strong>, −90° bandwidth
    <strong>{hz(frf.bandwidth_90deg_hz)}</strong>; gain at the lowest lines
    {frf.low_frequency_gain_db.toFixed(1)} dB; mean coherence {frf.mean_coherence.toFixed(3)};
    {frf.lines} lines from {frf.band_hz[0].toFixed(2)} to {frf.band_hz[1].toFixed(0)} Hz,
    {frf.segments} {frf.method === "periodic" ? "periods" : "Welch segments"} averaged
    ({frf.input_channel} → {frf.output_channel}).
  </p>
  <Chart title={`Gain, ${frf.joint}`} series={gainSeries} data={gain.data} xLog xLabel="frequency (Hz)" yLabel="gain (dB)" bands={gainBands} height={200} />
  <Chart title={`Phase, ${frf.joint}`} series={phaseSeries} data={phase.data} xLog xLabel="frequency (Hz)" yLabel="phase (deg)" yRange={phase.range} bands={phaseBands} height={200} />
  <Chart title={`Coherence, ${frf.joint}`} series={coherenceSeries} data={coherenceData} xLog xLabel="frequency (Hz)" yLabel="coherence" yRange={coherenceRange} height={160} />
</article>

<style>
  .frf h3 { margin: 0 0 0.4rem; }
  .facts { margin: 0 0 0.6rem; font-size: 0.92rem; }
</style>
