<script lang="ts">
  // One stored version, read-only: its facts, blocks, the other versions of its name, and the
  // preview of the reference it plays.
  import { api, errorText, type Schemas } from "../../lib/api";
  import { route } from "../../lib/router.svelte";
  import { session } from "../../lib/session.svelte";
  import Preview from "./Preview.svelte";
  import { durationText, kindLabel, num, summary } from "./blocks";
  import { creatorName, loadCreators } from "./creators.svelte";
  import { flash } from "./flash.svelte";

  interface Props {
    protocolId: string;
  }
  let { protocolId }: Props = $props();

  let p = $state<Schemas["ProtocolPublic"] | null>(null);
  let versions = $state<Schemas["ProtocolPublic"][]>([]);
  let preview = $state<Schemas["ProtocolPreviewPublic"] | null>(null);
  let error = $state<string | null>(null);
  let previewError = $state<string | null>(null);
  let notice = $state<string | null>(flash.take());

  $effect(() => {
    const id = protocolId;
    void (async () => {
      p = null;
      preview = null;
      const { data, error: e } = await api.GET("/api/v1/protocols/{protocol_id}", { params: { path: { protocol_id: id } } });
      if (data === undefined) {
        error = errorText(e);
        return;
      }
      error = null;
      p = data;
      await loadCreators([data.created_by]);
      const [vs, pv] = await Promise.all([
        api.GET("/api/v1/protocols", { params: { query: { name: data.name, limit: 200 } } }),
        api.POST("/api/v1/protocols/preview", { body: data.body }),
      ]);
      versions = vs.data?.data ?? [];
      preview = pv.data ?? null;
      previewError = pv.data === undefined ? errorText(pv.error) : null;
    })();
  });
  const joints = $derived(p === null ? [] : [...new Set(p.body.blocks.flatMap((b) => (b.joints ?? []).map((j) => (typeof j === "number" ? `q${j}` : j))))]);
</script>

<p><a href="#/protocols">← Protocols</a></p>
{#if error}
  <h1>Protocol</h1>
  <p role="alert" class="field-error">{error}</p>
{:else if p === null}
  <p>Loading…</p>
{:else}
  {#if notice}<p class="notice" role="status">{notice}</p>{/if}
  <div class="head">
    <h1>{p.name} <span class="version">version {p.version}</span></h1>
    <button class="primary" type="button" disabled={!session.can("operator")} onclick={() => route.go(`/protocols/${protocolId}/edit`)}>
      {p.locked ? "Edit as a new version" : "Edit"}
    </button>
  </div>
  {#if p.description}<p>{p.description}</p>{/if}
  <dl class="facts">
    <dt>Kind</dt><dd>{p.kind}</dd>
    <dt>Duration</dt><dd>{durationText(p.duration_s)}</dd>
    <dt>Created</dt><dd>{new Date(p.created_at).toLocaleString()} by {p.builtin ? "the built-in library" : creatorName(p.created_by)}</dd>
    <dt>State</dt><dd>{p.locked ? "run: this version never changes; an edit is stored as a new version" : "never run: an edit changes it in place"}</dd>
    <dt>Order</dt><dd>{p.body.randomize_order ? `random (seed ${p.body.seed})` : "as listed"}</dd>
    {#if p.kind === "position"}<dt>Start pose</dt><dd>{(p.body.start_pose_deg ?? []).map((v, j) => `q${j + 1} ${num(v)} deg`).join(", ")}</dd>{/if}
  </dl>
  <h2>Blocks</h2>
  <table>
    <thead><tr><th scope="col">#</th><th scope="col">Kind</th><th scope="col">Settings</th><th scope="col">Repetitions</th><th scope="col">Rest after</th><th scope="col">Label</th></tr></thead>
    <tbody>
      {#each p.body.blocks as b, i (i)}
        <tr>
          <td>{i + 1}</td><td>{kindLabel(b.kind)}</td><td>{summary(b)}</td><td>{b.repetitions}</td><td>{num(b.rest_after_s)} s</td><td>{b.label}</td>
        </tr>
      {/each}
    </tbody>
  </table>
  <h2>Preview</h2>
  {#if preview}
    <Preview {preview} {joints} />
  {:else if previewError}
    <p class="field-error">No preview: {previewError}</p>
  {:else}
    <p>Computing the preview…</p>
  {/if}
  {#if versions.length > 1}
    <h2>Versions of “{p.name}”</h2>
    <ul>
      {#each versions as v (v.id)}
        <li>
          {#if v.id === p.id}<strong>version {v.version} (this one)</strong>{:else}<a href={`#/protocols/${v.id}`}>version {v.version}</a>{/if}
          — {new Date(v.created_at).toLocaleString()}, {v.locked ? "run" : "never run"}
        </li>
      {/each}
    </ul>
  {/if}
{/if}

<style>
  .head { display: flex; align-items: center; justify-content: space-between; gap: 1rem; }
  .version { font-weight: 400; color: var(--muted); font-size: 1.1rem; }
  .facts { display: grid; grid-template-columns: max-content 1fr; gap: 0.2rem 1rem; }
  .facts dt { font-weight: 600; }
  .facts dd { margin: 0; }
  .notice { background: #e3f4e8; border: 1px solid var(--ok); padding: 0.5rem 0.7rem; border-radius: 4px; }
</style>
