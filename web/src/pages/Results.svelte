<script lang="ts">
  // Results: the finished trials (#/results) and one trial's results (#/results/<trial id>):
  // its recorded signals, its frequency response or tracking errors, and its 3D replay.
  import { route } from "../lib/router.svelte";
  import TrialList from "./results/TrialList.svelte";
  import TrialResults from "./results/TrialResults.svelte";

  const trialId = $derived(route.parts[1] ?? null);
</script>

{#if trialId === null}
  <TrialList />
{:else}
  {#key trialId}
    <TrialResults {trialId} />
  {/key}
{/if}
