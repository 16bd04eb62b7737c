<script lang="ts">
  // The 3D view on its own page: live or the replay of a trial (by its id), and a link that
  // opens the view in a tab of its own.
  import View3D from "../lib/View3D.svelte";
  import { api } from "../lib/api";

  let mode = $state<"live" | "replay">("live");
  let trialInput = $state("");
  let replaying = $state<string | undefined>(undefined);
  let message = $state("");

  async function goLive(): Promise<void> {
    replaying = undefined;
    const r = await api.POST("/api/v1/viewer/live");
    message = r.data ? "Showing the live station." : `Could not switch: ${r.response.status}`;
  }

  function replay(event: SubmitEvent): void {
    event.preventDefault();
    const id = trialInput.trim();
    if (id === "") {
      message = "Type the id of a trial to replay.";
      return;
    }
    replaying = id;
    message = `Replaying trial ${id}.`;
  }

  function choose(next: "live" | "replay"): void {
    mode = next;
    if (next === "live") void goLive();
  }
</script>

<h1>3D view</h1>

<div class="controls">
  <fieldset>
    <legend>Show</legend>
    <label><input type="radio" name="view-mode" value="live" checked={mode === "live"}
        onchange={() => choose("live")} /> Live station</label>
    <label><input type="radio" name="view-mode" value="replay" checked={mode === "replay"}
        onchange={() => choose("replay")} /> Replay a trial</label>
  </fieldset>
  {#if mode === "replay"}
    <form onsubmit={replay}>
      <label for="replay-trial">Trial id</label>
      <input id="replay-trial" bind:value={trialInput} autocomplete="off" />
      <button type="submit">Replay</button>
    </form>
  {/if}
  <a href="/viewer/" target="_blank" rel="noopener">Open in its own tab</a>
</div>
<p class="message" role="status">{message}</p>

{#key replaying}
  <View3D trialId={replaying} />
{/key}

<style>
  .controls {
    display: flex;
    flex-wrap: wrap;
    gap: 1rem;
    align-items: center;
    margin-bottom: 0.5rem;
  }
  fieldset {
    display: flex;
    gap: 1rem;
    border: 1px solid #8a8f98;
    border-radius: 4px;
  }
  form {
    display: flex;
    gap: 0.5rem;
    align-items: center;
  }
  .message {
    min-height: 1.2em;
    margin: 0 0 0.5rem;
  }
</style>
