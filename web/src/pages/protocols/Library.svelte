<script lang="ts">
  // The protocol library: every stored version (or the newest of each name), with filters.
  import { api, errorText, type Schemas } from "../../lib/api";
  import { route } from "../../lib/router.svelte";
  import { session } from "../../lib/session.svelte";
  import { durationText, kindLabel } from "./blocks";
  import { creatorName, loadCreators } from "./creators.svelte";

  type P = Schemas["ProtocolPublic"];
  let rows = $state<P[]>([]);
  let count = $state(0);
  let error = $state<string | null>(null);
  let loading = $state(true);

  let text = $state("");
  let kind = $state<"" | "torque" | "position">("");
  let latest = $state(true);
  let origin = $state<"" | "builtin" | "own">("");

  $effect(() => {
    const onlyLatest = latest;
    loading = true;
    void (async () => {
      const { data, error: e } = await api.GET("/api/v1/protocols", { params: { query: { latest: onlyLatest, limit: 200 } } });
      loading = false;
      if (data === undefined) {
        error = errorText(e);
        return;
      }
      error = null;
      rows = data.data;
      count = data.count;
      await loadCreators(rows.map((r) => r.created_by));
    })();
  });

  const shown = $derived(
    rows.filter(
      (p) =>
        (text === "" || `${p.name} ${p.description}`.toLowerCase().includes(text.toLowerCase())) &&
        (kind === "" || p.kind === kind) &&
        (origin === "" || (origin === "builtin") === p.builtin),
    ),
  );
  const blockKinds = (p: P): string => [...new Set(p.body.blocks.map((b) => kindLabel(b.kind)))].join(", ");
  const when = (iso: string): string => new Date(iso).toLocaleString();
</script>

<div class="head">
  <h1>Protocols</h1>
  <button class="primary" type="button" disabled={!session.can("operator")} onclick={() => route.go("/protocols/new")}>New protocol</button>
</div>
{#if !session.can("operator")}<p class="hint">Your role ({session.user?.role}) can read and preview protocols; operators and above write them.</p>{/if}

<form class="filters" aria-label="Filters" onsubmit={(e) => e.preventDefault()}>
  <div>
    <label for="f-text">Name or description contains</label>
    <input id="f-text" type="search" bind:value={text} />
  </div>
  <div>
    <label for="f-kind">Kind</label>
    <select id="f-kind" bind:value={kind}>
      <option value="">torque and position</option>
      <option value="torque">torque</option>
      <option value="position">position</option>
    </select>
  </div>
  <div>
    <label for="f-origin">Origin</label>
    <select id="f-origin" bind:value={origin}>
      <option value="">built in and own</option>
      <option value="builtin">built in</option>
      <option value="own">written here</option>
    </select>
  </div>
  <div>
    <label class="check"><input type="checkbox" bind:checked={latest} /> Newest version of each name only</label>
  </div>
</form>

{#if error}
  <p role="alert" class="field-error">The protocols cannot be loaded: {error}</p>
{:else if loading && rows.length === 0}
  <p>Loading…</p>
{:else}
  <p class="hint" role="status">{shown.length} of {count} {latest ? "protocols" : "versions"} shown.</p>
  <table>
    <caption class="visually-hidden">Protocol versions</caption>
    <thead>
      <tr><th scope="col">Name</th><th scope="col">Version</th><th scope="col">Kind</th><th scope="col">Blocks</th><th scope="col">Duration</th><th scope="col">Created by</th><th scope="col">Created</th><th scope="col">State</th></tr>
    </thead>
    <tbody>
      {#each shown as p (p.id)}
        <tr>
          <td><a href={`#/protocols/${p.id}`}>{p.name}</a></td>
          <td>{p.version}</td>
          <td>{p.kind}</td>
          <td>{blockKinds(p)} ({p.body.blocks.length})</td>
          <td>{durationText(p.duration_s)}</td>
          <td>{p.builtin ? "built in" : creatorName(p.created_by)}</td>
          <td>{when(p.created_at)}</td>
          <td>{p.locked ? "run (fixed)" : "never run"}</td>
        </tr>
      {:else}
        <tr><td colspan="8">No protocol matches the filters.</td></tr>
      {/each}
    </tbody>
  </table>
{/if}

<style>
  .head { display: flex; align-items: center; justify-content: space-between; }
  .filters { display: flex; flex-wrap: wrap; gap: 0 1.2rem; align-items: flex-end; margin-bottom: 0.5rem; }
  .check { display: flex; gap: 0.35rem; align-items: center; }
  .hint { color: var(--muted); font-size: 0.9rem; }
</style>
