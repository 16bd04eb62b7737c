<script lang="ts">
  // The reference a protocol would play (POST /protocols/preview: nothing stored), per joint,
  // with the device's limits as dashed lines: torque for a torque protocol, angle for a
  // position protocol. The limits are also written out, so that colour is not the only signal.
  import Chart, { type SeriesSpec } from "../../lib/Chart.svelte";
  import type { Schemas } from "../../lib/api";
  import { JOINT_COLOURS, durationText } from "./blocks";

  interface Props {
    preview: Schemas["ProtocolPreviewPublic"];
    /** The joints the protocol names (others are plotted only if none are named). */
    joints: string[];
  }
  let { preview, joints }: Props = $props();

  const DASHES: number[][] = [[], [8, 3], [2, 2], [10, 3, 2, 3]];
  const shown = $derived(
    preview.joints.filter((j) => joints.length === 0 || joints.includes(j.joint)),
  );
  const torque = $derived(preview.kind === "torque");
  const series = $derived<SeriesSpec[]>(
    shown.map((j, i) => ({
      label: `${j.joint} ${torque ? "torque (N m)" : "angle (deg)"}`,
      stroke: JOINT_COLOURS[j.joint] ?? "#333",
      dash: DASHES[i % DASHES.length],
    })),
  );
  const data = $derived<[number[], ...number[][]]>([
    preview.t_s,
    ...shown.map((j) => (torque ? j.torque_nm : j.angle_deg)),
  ]);
  const bands = $derived(
    torque
      ? [
          { value: shown[0]?.torque_limit_nm ?? 36, color: "#a4000f" },
          { value: -(shown[0]?.torque_limit_nm ?? 36), color: "#a4000f" },
        ]
      : shown.flatMap((j) => [
          { value: j.rom_min_deg, color: JOINT_COLOURS[j.joint] ?? "#333" },
          { value: j.rom_max_deg, color: JOINT_COLOURS[j.joint] ?? "#333" },
        ]),
  );
  // keep the limits in view: the plot's range spans the reference and the limits
  const yRange = $derived.by<[number, number]>(() => {
    const values = [...data.slice(1).flat(), ...bands.map((b) => b.value)];
    const lo = Math.min(...values);
    const hi = Math.max(...values);
    const pad = (hi - lo) * 0.05 || 1;
    return [lo - pad, hi + pad];
  });
</script>

<section class="preview" aria-label="Preview of the reference">
  <Chart
    title={torque ? "Reference torque per joint" : "Reference angle per joint"}
    {series}
    {data}
    {bands}
    {yRange}
    yLabel={torque ? "torque (N m)" : "angle (deg)"}
    height={260}
  />
  <p class="facts">
    {preview.kind === "torque" ? "Torque" : "Position"} protocol, {durationText(preview.duration_s)}
    ({preview.points} plotted points of a {preview.sample_rate_hz.toFixed(0)} Hz program; each
    point pair is the minimum and maximum of its span, so peaks are kept).
  </p>
  <p class="facts">
    Dashed lines: the device's limits —
    {#if torque}
      torque ±{shown[0]?.torque_limit_nm ?? 36} N m.
    {:else}
      {#each shown as j, i (j.joint)}{i > 0 ? "; " : ""}{j.joint} range {j.rom_min_deg} to {j.rom_max_deg} deg{/each}.
    {/if}
  </p>
</section>

<style>
  .preview { margin-top: 0.5rem; }
  .facts { color: var(--muted); font-size: 0.9rem; margin: 0.2rem 0; }
</style>
