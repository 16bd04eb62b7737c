<script lang="ts">
  // A new protocol, or an edit of a stored version. Nothing is stored until Save: "Check and
  // preview" asks the server (POST /protocols/preview, checked against the device) and plots
  // the reference; every problem of a 422 is shown at its field. Save is POST /protocols (new)
  // or PUT /protocols/{id}: in place if the version never ran, else a new version (201).
  import { api, errorText, fieldErrors, type Schemas } from "../../lib/api";
  import { route } from "../../lib/router.svelte";
  import { session } from "../../lib/session.svelte";
  import BlockForm from "./BlockForm.svelte";
  import Preview from "./Preview.svelte";
  import { apiFields, bodyOf, draftOf, newBlock, type BlockDraft, type ProtocolBody } from "./blocks";
  import { flash } from "./flash.svelte";

  interface Props {
    /** The version to edit; undefined: a new protocol. */
    protocolId?: string;
  }
  let { protocolId }: Props = $props();

  let name = $state("");
  let description = $state("");
  let startPose = $state<(number | null)[]>([20, 20, 0, 80]);
  let randomize = $state(false);
  let seed = $state<number | null>(0);
  let blocks = $state<BlockDraft[]>([newBlock()]);
  let original = $state<Schemas["ProtocolPublic"] | null>(null);
  let loadError = $state<string | null>(null);

  let errors = $state<Record<string, string>>({});
  let message = $state<string | null>(null);
  let busy = $state<"" | "check" | "save">("");
  let preview = $state<Schemas["ProtocolPreviewPublic"] | null>(null);

  $effect(() => {
    if (protocolId === undefined) return;
    const id = protocolId;
    void (async () => {
      const { data, error } = await api.GET("/api/v1/protocols/{protocol_id}", { params: { path: { protocol_id: id } } });
      if (data === undefined) {
        loadError = errorText(error);
        return;
      }
      original = data;
      name = data.body.name;
      description = data.body.description ?? "";
      startPose = [...(data.body.start_pose_deg ?? [20, 20, 0, 80])];
      randomize = data.body.randomize_order ?? false;
      seed = data.body.seed ?? 0;
      blocks = data.body.blocks.map(draftOf);
    })();
  });

  const kinds = $derived(new Set(blocks.map((b) => b.kind)));
  const position = $derived(kinds.has("ramp_and_hold") || kinds.has("cycloid") || kinds.has("hold"));
  const usedJoints = $derived([...new Set(blocks.flatMap((b) => b.joints))].sort());

  function body(): ProtocolBody {
    return {
      name,
      description,
      blocks: blocks.map(bodyOf),
      start_pose_deg: startPose.map((v) => (v === null || Number.isNaN(v) ? null : v)) as number[],
      randomize_order: randomize,
      seed: (seed === null || Number.isNaN(seed) ? null : seed) as number,
    };
  }

  // Any edit makes the last check's answer stale: the preview and the errors are of another body.
  let checkedFor = $state("");
  const current = $derived(JSON.stringify(body()));
  const stale = $derived(checkedFor !== "" && checkedFor !== current);

  function err(key: string): string | undefined {
    const found = Object.entries(errors)
      .filter(([k]) => k === key || k.startsWith(`${key}.`))
      .map(([, v]) => v);
    return found.length > 0 ? found.join("; ") : undefined;
  }

  /** Errors that have no field of their own on the form (listed at the top). */
  const unplaced = $derived(
    Object.entries(errors).filter(([k]) => {
      if (["name", "description", "randomize_order", "seed"].some((f) => k === f || k.startsWith(`${f}.`))) return false;
      if (/^start_pose_deg\.\d+/.test(k)) return false;
      const m = /^blocks\.(\d+)\.([a-z_]+)/.exec(k);
      if (m) {
        const b = blocks[Number(m[1])];
        return b === undefined || !apiFields(b.kind).includes(m[2]);
      }
      return true;
    }),
  );

  function answer(status: number, error: unknown): void {
    if (status === 422) {
      errors = fieldErrors(error);
      const n = Object.keys(errors).length;
      message = `The protocol has ${n} problem${n === 1 ? "" : "s"}, shown at ${n === 1 ? "its field" : "their fields"}. Nothing was stored.`;
    } else {
      errors = {};
      message = `The server refused it (${status}): ${errorText(error)}`;
    }
  }

  async function check(): Promise<void> {
    busy = "check";
    message = null;
    const sent = current;
    const { data, error, response } = await api.POST("/api/v1/protocols/preview", { body: body() });
    busy = "";
    checkedFor = sent;
    if (data === undefined) {
      preview = null;
      answer(response.status, error);
      return;
    }
    errors = {};
    preview = data;
    message = "No problems against the device's limits. Nothing is stored until you save.";
  }

  async function save(): Promise<void> {
    busy = "save";
    message = null;
    const result =
      protocolId === undefined
        ? await api.POST("/api/v1/protocols", { body: body() })
        : await api.PUT("/api/v1/protocols/{protocol_id}", { params: { path: { protocol_id: protocolId } }, body: body() });
    busy = "";
    const { data, error, response } = result;
    if (data === undefined) {
      preview = null;
      checkedFor = current;
      answer(response.status, error);
      return;
    }
    if (protocolId === undefined) {
      flash.text = `Stored “${data.name}” as version ${data.version}.`;
    } else if (response.status === 201) {
      flash.text = `Version ${original?.version ?? "?"} has been run, so it stays as it was: your changes are stored as the new version ${data.version}.`;
    } else {
      flash.text = `Version ${data.version} had never been run: it was changed in place.`;
    }
    route.go(`/protocols/${data.id}`);
  }

  function move(i: number, by: -1 | 1): void {
    const j = i + by;
    if (j < 0 || j >= blocks.length) return;
    const copy = [...blocks];
    [copy[i], copy[j]] = [copy[j], copy[i]];
    blocks = copy;
  }

  function submit(event: SubmitEvent): void {
    event.preventDefault();
    void save();
  }

  const JOINT_LABELS = ["q1 abduction", "q2 flexion", "q3 rotation", "q4 elbow"];
</script>

<p><a href={protocolId ? `#/protocols/${protocolId}` : "#/protocols"}>← Back</a></p>
<h1>{protocolId === undefined ? "New protocol" : `Edit “${original?.name ?? "…"}” version ${original?.version ?? ""}`}</h1>

{#if !session.can("operator")}
  <p role="alert">Your role ({session.user?.role}) cannot write protocols: operators and above can.</p>
{:else if loadError}
  <p role="alert" class="field-error">The protocol cannot be loaded: {loadError}</p>
{:else}
  {#if original?.locked}
    <p class="note">This version has been run: it never changes. Saving stores your edit as a new version of “{original.name}”.</p>
  {/if}
  <form onsubmit={submit} novalidate>
    <section class="panel">
      <h2>Protocol</h2>
      <div class="grid">
        <div>
          <label for="p-name">Name</label>
          <input id="p-name" bind:value={name} maxlength="100" required aria-invalid={err("name") ? "true" : undefined} aria-describedby={err("name") ? "p-name-err" : "p-name-hint"} />
          {#if err("name")}<p class="field-error" id="p-name-err">{err("name")}</p>{:else}<p class="hint" id="p-name-hint">Letters, digits, space and _ . ( ) -; an existing name gets its next version.</p>{/if}
        </div>
        <div class="wide">
          <label for="p-desc">Description</label>
          <textarea id="p-desc" rows="2" bind:value={description} aria-invalid={err("description") ? "true" : undefined}></textarea>
          {#if err("description")}<p class="field-error">{err("description")}</p>{/if}
        </div>
      </div>
      <fieldset class="pose">
        <legend>Start pose (deg){position ? "" : " — used by position protocols only"}</legend>
        <div class="grid">
          {#each JOINT_LABELS as label, j (j)}
            <div>
              <label for={`p-pose-${j}`}>{label}</label>
              <input id={`p-pose-${j}`} type="number" step="any" bind:value={startPose[j]} aria-invalid={err(`start_pose_deg.${j}`) ? "true" : undefined} aria-describedby={err(`start_pose_deg.${j}`) ? `p-pose-${j}-err` : undefined} />
              {#if err(`start_pose_deg.${j}`)}<p class="field-error" id={`p-pose-${j}-err`}>{err(`start_pose_deg.${j}`)}</p>{/if}
            </div>
          {/each}
        </div>
      </fieldset>
      <div class="grid">
        <div>
          <label class="check"><input type="checkbox" bind:checked={randomize} /> Play the block repetitions in random order</label>
          {#if err("randomize_order")}<p class="field-error">{err("randomize_order")}</p>{/if}
        </div>
        <div>
          <label for="p-seed">Random-order seed (recorded)</label>
          <input id="p-seed" type="number" step="1" bind:value={seed} disabled={!randomize} aria-invalid={err("seed") ? "true" : undefined} aria-describedby={err("seed") ? "p-seed-err" : undefined} />
          {#if err("seed")}<p class="field-error" id="p-seed-err">{err("seed")}</p>{/if}
        </div>
      </div>
    </section>

    <section class="panel">
      <h2>Blocks ({blocks.length})</h2>
      {#each blocks as block, i (block.uid)}
        <BlockForm
          bind:block={blocks[i]}
          index={i}
          count={blocks.length}
          {errors}
          onremove={() => (blocks = blocks.filter((b) => b.uid !== block.uid))}
          onmove={(by) => move(i, by)}
        />
      {/each}
      <button type="button" onclick={() => (blocks = [...blocks, newBlock(position ? "ramp_and_hold" : "torque_prbs")])}>+ Add a block</button>
    </section>

    <div class="actions" aria-live="polite">
      {#if message}
        <p class={Object.keys(errors).length > 0 ? "problems" : "ok"} role="status">{message}</p>
      {/if}
      {#if unplaced.length > 0}
        <ul class="field-error">
          {#each unplaced as [k, v] (k)}<li><code>{k || "protocol"}</code>: {v}</li>{/each}
        </ul>
      {/if}
      <button type="button" onclick={check} disabled={busy !== ""}>{busy === "check" ? "Checking…" : "Check and preview"}</button>
      <button type="submit" class="primary" disabled={busy !== ""}>{busy === "save" ? "Saving…" : "Save"}</button>
    </div>

    <section class="panel">
      <h2>Preview</h2>
      {#if preview}
        {#if stale}<p class="note" role="status">The form changed since this preview: check again to update it.</p>{/if}
        <Preview {preview} joints={usedJoints} />
      {:else}
        <p class="hint">“Check and preview” plots the reference each joint would follow.</p>
      {/if}
    </section>
  </form>
{/if}

<style>
  .grid { display: grid; grid-template-columns: repeat(auto-fill, minmax(13rem, 1fr)); gap: 0 1rem; }
  .grid input, .grid textarea { width: 100%; }
  .grid input[type="checkbox"] { width: auto; }
  .wide { grid-column: span 2; }
  .pose { border: none; padding: 0; margin: 0.6rem 0 0; }
  .pose legend { font-weight: 700; }
  .check { display: flex; align-items: center; gap: 0.5rem; margin-top: 2rem; }
  .hint { color: var(--muted); font-size: 0.88rem; margin: 0.15rem 0 0; }
  .note { background: #fff4c2; border: 1px solid #d8b400; padding: 0.45rem 0.6rem; border-radius: 4px; }
  .actions { padding: 0.5rem 0; margin-bottom: 1rem; display: flex; flex-wrap: wrap; gap: 0.6rem; align-items: center; }
  .actions p, .actions ul { flex-basis: 100%; margin: 0; }
  .problems { color: #a4000f; font-weight: 600; }
  .ok { color: var(--ok); font-weight: 600; }
  h2 { margin-top: 0; font-size: 1.1rem; }
</style>
