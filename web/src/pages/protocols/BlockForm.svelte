<script lang="ts">
  // The form of one block: its kind (one of the schema's), and the fields that kind uses, each
  // with its unit in the label and the API's error for it shown right below it.
  import {
    INTEGER_FIELDS,
    KINDS,
    LABELS,
    numberFields,
    usesJoints,
    usesPhase,
    usesReturn,
    type BlockDraft,
  } from "./blocks";

  interface Props {
    block: BlockDraft;
    index: number;
    count: number;
    errors: Record<string, string>;
    onremove: () => void;
    onmove: (by: -1 | 1) => void;
  }
  let { block = $bindable(), index, count, errors, onremove, onmove }: Props = $props();

  const JOINTS = ["q1", "q2", "q3", "q4"];
  const JOINT_NAMES: Record<string, string> = {
    q1: "q1 shoulder abduction",
    q2: "q2 shoulder flexion",
    q3: "q3 shoulder rotation",
    q4: "q4 elbow flexion",
  };
  const id = (f: string): string => `b${block.uid}-${f}`;
  function err(field: string): string | undefined {
    const key = `blocks.${index}.${field}`;
    const found = Object.entries(errors)
      .filter(([k]) => k === key || k.startsWith(`${key}.`))
      .map(([, v]) => v);
    return found.length > 0 ? found.join("; ") : undefined;
  }
  function toggleJoint(j: string, on: boolean): void {
    const set = new Set(block.joints);
    if (on) set.add(j);
    else set.delete(j);
    block.joints = JOINTS.filter((x) => set.has(x));
  }
</script>

<fieldset class="block">
  <legend>Block {index + 1}</legend>
  <div class="tools">
    <button type="button" onclick={() => onmove(-1)} disabled={index === 0} aria-label={`Move block ${index + 1} up`}>↑ Up</button>
    <button type="button" onclick={() => onmove(1)} disabled={index === count - 1} aria-label={`Move block ${index + 1} down`}>↓ Down</button>
    <button type="button" onclick={onremove} disabled={count === 1} aria-label={`Remove block ${index + 1}`}>Remove</button>
  </div>
  <div class="grid">
    <div>
      <label for={id("kind")}>Kind</label>
      <select id={id("kind")} bind:value={block.kind} aria-invalid={err("kind") ? "true" : undefined} aria-describedby={err("kind") ? id("kind-err") : undefined}>
        {#each KINDS as k (k.kind)}<option value={k.kind}>{k.label}</option>{/each}
      </select>
      {#if err("kind")}<p class="field-error" id={id("kind-err")}>{err("kind")}</p>{/if}
    </div>
    <div>
      <label for={id("label")}>Label (optional)</label>
      <input id={id("label")} bind:value={block.label} maxlength="100" aria-invalid={err("label") ? "true" : undefined} aria-describedby={err("label") ? id("label-err") : undefined} />
      {#if err("label")}<p class="field-error" id={id("label-err")}>{err("label")}</p>{/if}
    </div>
  </div>
  {#if usesJoints(block.kind)}
    <fieldset class="joints" aria-describedby={err("joints") ? id("joints-err") : undefined}>
      <legend>Joints</legend>
      {#each JOINTS as j (j)}
        <label class="check">
          <input type="checkbox" checked={block.joints.includes(j)} onchange={(e) => toggleJoint(j, e.currentTarget.checked)} />
          {JOINT_NAMES[j]}
        </label>
      {/each}
      {#if err("joints")}<p class="field-error" id={id("joints-err")}>{err("joints")}</p>{/if}
    </fieldset>
  {/if}
  <div class="grid">
    {#each numberFields(block.kind) as f (f)}
      <div>
        <label for={id(f)}>{LABELS[f]}</label>
        <input
          id={id(f)}
          type="number"
          step={INTEGER_FIELDS.has(f) ? "1" : "any"}
          bind:value={block[f]}
          aria-invalid={err(f) ? "true" : undefined}
          aria-describedby={err(f) ? id(`${f}-err`) : undefined}
        />
        {#if err(f)}<p class="field-error" id={id(`${f}-err`)}>{err(f)}</p>{/if}
      </div>
    {/each}
    {#if usesPhase(block.kind)}
      <div>
        <label for={id("phase")}>Phases</label>
        <select id={id("phase")} bind:value={block.phase}>
          <option value="schroeder">Schroeder (low crest factor)</option>
          <option value="random">Random</option>
        </select>
        {#if err("phase")}<p class="field-error">{err("phase")}</p>{/if}
      </div>
    {/if}
    {#if usesReturn(block.kind)}
      <div>
        <label class="check inline">
          <input type="checkbox" bind:checked={block.return_to_start} />
          Return to the start pose after the hold
        </label>
        {#if err("return_to_start")}<p class="field-error">{err("return_to_start")}</p>{/if}
      </div>
    {/if}
  </div>
</fieldset>

<style>
  .block { border: 1px solid var(--line); border-radius: 6px; margin: 0 0 0.8rem; padding: 0.5rem 0.9rem 0.8rem; background: #fbfcfd; position: relative; }
  .block > legend { font-weight: 700; padding: 0 0.3rem; }
  .tools { display: flex; gap: 0.4rem; justify-content: flex-end; }
  .grid { display: grid; grid-template-columns: repeat(auto-fill, minmax(13rem, 1fr)); gap: 0 1rem; }
  .grid input, .grid select { width: 100%; }
  .grid input[type="checkbox"] { width: auto; }
  .joints { border: none; padding: 0; margin: 0.5rem 0 0; display: flex; flex-wrap: wrap; gap: 0 1.2rem; }
  .joints legend { font-weight: 600; padding: 0; margin-bottom: 0.2rem; }
  .check { display: flex; align-items: center; gap: 0.35rem; font-weight: 400; margin: 0.2rem 0; }
  .inline { margin-top: 2rem; }
</style>
