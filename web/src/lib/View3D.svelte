<script lang="ts">
  // The embedded 3D view (to be built): live pose, or the replay of a trial.
  interface Props {
    /** Replay this trial instead of the live pose. */
    trialId?: string;
  }
  let { trialId }: Props = $props();
</script>

<p>The 3D view is not built yet{trialId ? ` (replay of ${trialId})` : ""}.</p>
