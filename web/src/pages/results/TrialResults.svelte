<script lang="ts">
  // One finished trial: what it was, its recorded signals (zoomable), its analysis (the
  // frequency response of a PRBS or multisine trial, the tracking errors of a position trial)
  // and its 3D replay.
  import { api, errorText, type Schemas } from "../../lib/api";
  import View3D from "../../lib/View3D.svelte";
  import FrequencyResponse from "./FrequencyResponse.svelte";
  import SignalPlots from "./SignalPlots.svelte";
  import TrackingErrors from "./TrackingErrors.svelte";

  interface Props {
    trialId: string;
  }
  let { trialId }: Props = $props();

  let trial = $state<Schemas["TrialPublic"] | null>(null);
  let analysis = $state<Schemas["TrialAnalysisPublic"] | null>(null);
  let error = $state<string | null>(null);
  let analysisError = $state<string | null>(null);

  async function load(id: string): Promise<void> {
    const t = await api.GET("/api/v1/trials/{trial_id}", { params: { path: { trial_id: id } } });
    if (t.data === undefined) {
      error = errorText(t.error);
      return;
    }
    trial = t.data;
    const a = await api.GET("/api/v1/trials/{trial_id}/analysis", { params: { path: { trial_id: id } } });
    if (a.data === undefined) analysisError = errorText(a.error);
    else analysis = a.data;
  }

  $effect(() => {
    void load(trialId);
  });

  /** Joints the protocol perturbs (from the analysis), q1..q4 when it does not say. */
  const joints = $derived.by((): string[] => {
    if (analysis === null) return [];
    const fromFrf = analysis.frequency_responses.map((f) => f.joint);
    const fromTracking = analysis.tracking.filter((j) => j.perturbed).map((j) => j.joint);
    const all = [...new Set([...fromFrf, ...fromTracking])].sort();
    return all.length > 0 ? all : ["q1", "q2", "q3", "q4"];
  });
</script>

<p><a href="#/results">← All results</a></p>
{#if error !== null}
  <h1>Results</h1>
  <p role="alert" class="field-error">Could not load trial {trialId}: {error}</p>
{:else if trial === null}
  <h1>Results</h1>
  <p>Loading the trial…</p>
{:else}
  <h1>Results: {trial.protocol_name} v{trial.protocol_version}, run {trial.run}</h1>
  <dl class="facts panel">
    <div><dt>Status</dt><dd>{trial.status}{trial.status !== "completed" ? ` (${trial.reason})` : ""}</dd></div>
    <div><dt>Kind</dt><dd>{trial.mode} protocol</dd></div>
    <div><dt>Started</dt><dd>{new Date(trial.started_at).toLocaleString()}</dd></div>
    <div><dt>Duration</dt><dd>{trial.duration_s.toFixed(2)} s</dd></div>
    <div><dt>Samples recorded</dt><dd>{trial.samples_recorded ?? "unknown"}{trial.lost_samples ? `, ${trial.lost_samples} lost` : ""}</dd></div>
  </dl>

  {#if analysisError !== null}
    <p role="alert" class="field-error">No results for this trial: {analysisError}</p>
  {:else if analysis === null}
    <p>Analysing the recording…</p>
  {:else}
    <section aria-labelledby="signals-heading">
      <h2 id="signals-heading">Recorded signals</h2>
      <SignalPlots {trialId} mode={trial.mode} {joints} />
    </section>

    {#if analysis.kind === "frequency_response"}
      <section aria-labelledby="frf-heading">
        <h2 id="frf-heading">Torque frequency response</h2>
        <p class="note">
          From the torque reference the loop was given (the perturbation plus gravity
          compensation) to the measured spring torque, H1 estimate, averaged in logarithmic
          bins (as Fig. 12 of Otten et al. 2015).
        </p>
        {#each analysis.frequency_responses as frf (`${frf.block_index}-${frf.joint}`)}
          <FrequencyResponse {frf} />
        {/each}
      </section>
    {:else if analysis.kind === "tracking"}
      <section aria-labelledby="tracking-heading">
        <h2 id="tracking-heading">Position tracking</h2>
        <TrackingErrors joints={analysis.tracking} />
      </section>
    {/if}
    {#each analysis.notes as note, i (i)}
      <p class="note">{note}</p>
    {/each}
    <p class="note">Analysis computed in {(analysis.computed_in_s * 1000).toFixed(0)} ms{analysis.cached ? " (from the cache)" : ""}.</p>
  {/if}

  <section aria-labelledby="replay-heading">
    <h2 id="replay-heading">3D replay</h2>
    <View3D trialId={trialId} />
  </section>
{/if}

<style>
  .facts { display: flex; flex-wrap: wrap; gap: 0.5rem 2rem; margin: 0 0 1rem; }
  .facts dt { font-weight: 600; font-size: 0.85rem; color: var(--muted); }
  .facts dd { margin: 0; }
  .note { color: var(--muted); font-size: 0.9rem; }
  section { margin-bottom: 1.5rem; }
</style>
