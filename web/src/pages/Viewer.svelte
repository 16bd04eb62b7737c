<script lang="ts">
  // The 3D view on its own page: live or the replay of a trial (by its id), and a link that
  // opens the view in a tab of its own.
  import View3D from "../lib/View3D.svelte";
  import { api, errorText } from "../lib/api";
  import FieldError from "../lib/ui/FieldError.svelte";

  const UUID = /^[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}$/i;
  const ALLOWED = "the id of a recorded trial: 36 characters like 5f0c7a0e-8c1d-4f43-9d0e-2b1f7d3c9a11 (on the trial's results page)";

  let mode = $state<"live" | "replay">("live");
  let trialInput = $state("");
  let replaying = $state<string | undefined>(undefined);
  let message = $state("");
  let errors = $state<Record<string, string>>({});
  let checking = $state(false);

  async function goLive(): Promise<void> {
    replaying = undefined;
    const r = await api.POST("/api/v1/viewer/live");
    message = r.data ? "Showing the live station." : `Could not switch: ${r.response.status}`;
  }

  /** Replay the trial typed in, once the server knows it: a bad id is said at the field and
   *  the view stays as it was. */
  async function replay(event: SubmitEvent): Promise<void> {
    event.preventDefault();
    const id = trialInput.trim();
    errors = {};
    if (!UUID.test(id)) {
      errors = { trial: `${id === "" ? "Nothing typed" : `“${id}” is not a trial id`}: type ${ALLOWED}.` };
      return;
    }
    checking = true;
    const { data, error, response } = await api.GET("/api/v1/trials/{trial_id}", { params: { path: { trial_id: id } } });
    checking = false;
    if (data === undefined) {
      errors = { trial: response.status === 404 ? `No trial has the id “${id}”: type ${ALLOWED}.` : errorText(error) };
      return;
    }
    replaying = id;
    message = `Replaying trial ${id} (run ${data.run}).`;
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
      <input id="replay-trial" bind:value={trialInput} autocomplete="off" aria-invalid={errors.trial ? "true" : undefined}
        aria-describedby={errors.trial ? "err-replay-trial" : undefined} />
      <button type="submit" disabled={checking}>Replay</button>
      <FieldError id="replay-trial" {errors} field="trial" />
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
    flex-wrap: wrap;
    gap: 0.5rem;
    align-items: center;
    max-width: 44rem;
  }
  #replay-trial {
    width: 23rem;
  }
  form :global(.field-error) {
    flex-basis: 100%;
  }
  .message {
    min-height: 1.2em;
    margin: 0 0 0.5rem;
  }
</style>
