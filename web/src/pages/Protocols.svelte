<script lang="ts">
  // Protocols: #/protocols the library, #/protocols/new a new one, #/protocols/<id> one version
  // (read-only, with its preview), #/protocols/<id>/edit its edit.
  import { route } from "../lib/router.svelte";
  import Editor from "./protocols/Editor.svelte";
  import Library from "./protocols/Library.svelte";
  import View from "./protocols/View.svelte";

  const id = $derived(route.parts[1]);
  const action = $derived(route.parts[2]);
</script>

{#if id === undefined}
  <Library />
{:else if id === "new"}
  <Editor />
{:else if action === "edit"}
  {#key id}<Editor protocolId={id} />{/key}
{:else if action === undefined}
  {#key id}<View protocolId={id} />{/key}
{:else}
  <h1>Page not found</h1>
  <p>There is no protocol page <code>{route.path}</code>. <a href="#/protocols">Back to the protocols</a>.</p>
{/if}
