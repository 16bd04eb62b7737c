<script lang="ts">
  // The tracking errors of a position trial per joint (reference - measured angle over the
  // played program): RMS and largest, in mrad and degrees (as Table V of the paper).
  import type { Schemas } from "../../lib/api";

  interface Props {
    joints: Schemas["TrackingJointPublic"][];
  }
  let { joints }: Props = $props();
  const deg = (rad: number): string => ((rad * 180) / Math.PI).toFixed(2);
  const mrad = (rad: number): string => (rad * 1000).toFixed(1);
</script>

<table class="tracking">
  <caption>Reference against measured angle over the played program</caption>
  <thead>
    <tr><th scope="col">Joint</th><th scope="col">Moved by the protocol</th><th scope="col">RMS error</th><th scope="col">Largest error</th><th scope="col">at</th><th scope="col">Samples</th></tr>
  </thead>
  <tbody>
    {#each joints as j (j.joint)}
      <tr>
        <th scope="row">{j.joint}</th>
        <td>{j.perturbed ? "yes" : "no"}</td>
        <td>{mrad(j.rms_error_rad)} mrad ({deg(j.rms_error_rad)}°)</td>
        <td>{mrad(j.max_error_rad)} mrad ({deg(j.max_error_rad)}°)</td>
        <td>{j.max_error_at_s.toFixed(3)} s</td>
        <td>{j.samples}</td>
      </tr>
    {/each}
  </tbody>
</table>

<style>
  .tracking { margin-bottom: 1rem; background: var(--panel); }
  caption { text-align: left; font-weight: 600; padding: 0.3rem 0; }
</style>
