<script lang="ts">
  // The embedded 3D view: viser's page, proxied by the server at /viewer/ (docs/viewer.md).
  // Without `trialId` it shows the live station; with one it first asks the server to replay
  // that trial's recording. While the page loads it says so; when the server has no 3D view
  // (limpact serve --no-viewer) or the replay is refused, it says why instead.
  import { api } from "./api";

  interface Props {
    /** Replay this trial instead of the live pose. */
    trialId?: string;
    /** Height of the view (CSS length). */
    height?: string;
  }
  let { trialId, height = "70vh" }: Props = $props();

  let phase = $state<"checking" | "loading" | "ready" | "unavailable">("checking");
  let problem = $state("");
  let caption = $state("");

  function detailOf(error: unknown, fallback: string): string {
    if (error && typeof error === "object" && "detail" in error) {
      const d = (error as { detail: unknown }).detail;
      if (typeof d === "string") return d;
    }
    return fallback;
  }

  async function prepare(id: string | undefined): Promise<void> {
    phase = "checking";
    problem = "";
    const result = id
      ? await api.POST("/api/v1/trials/{trial_id}/replay", { params: { path: { trial_id: id } } })
      : await api.POST("/api/v1/viewer/live"); // the page shows the live station, not a replay left on
    if (result.data) {
      caption = result.data.title;
      phase = "loading";
    } else {
      problem = detailOf(result.error, `the server answered ${result.response.status}`);
      phase = "unavailable";
    }
  }

  $effect(() => {
    void prepare(trialId);
  });
</script>

<section class="view3d" aria-label="3D view">
  {#if phase === "unavailable"}
    <p class="problem" role="status">3D view unavailable: {problem}</p>
  {:else}
    {#if phase !== "ready"}
      <p class="loading" role="status">Loading the 3D view…</p>
    {/if}
    {#if phase !== "checking"}
      <iframe
        src="/viewer/"
        title={`3D view of the exoskeleton${caption ? ` (${caption})` : ""}`}
        class:hidden={phase !== "ready"}
        style:height
        onload={() => (phase = "ready")}
      ></iframe>
    {/if}
  {/if}
</section>

<style>
  .view3d {
    position: relative;
    width: 100%;
  }
  iframe {
    width: 100%;
    border: 1px solid #8a8f98;
    border-radius: 4px;
    display: block;
  }
  .hidden {
    visibility: hidden;
  }
  .loading {
    position: absolute;
    inset: 1rem auto auto 1rem;
    margin: 0;
  }
  .problem {
    padding: 1rem;
    border: 1px solid #b00020;
    border-radius: 4px;
  }
</style>
