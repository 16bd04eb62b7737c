<script lang="ts">
  // The don or doff checklist, one step after the other: who did each step and when (the
  // server's record), a timer since the first step, and the next step's confirm (operator) or
  // skip (clinician, with a reason that is audited as an override).
  import { api, errorText, fieldErrors, type Schemas } from "../../lib/api";
  import { session } from "../../lib/session.svelte";
  import { checklist, clock, type SessionState } from "./steps";

  interface Props {
    st: SessionState;
    reload: () => Promise<void>;
    kind: "don" | "doff";
    onnext: () => void;
  }
  let { st, reload, kind, onnext }: Props = $props();

  const cl = $derived(checklist(st, kind));
  const next = $derived(cl?.steps.find((s) => s.key === cl.next_step) ?? null);
  const closed = $derived(st.session.status === "closed");
  const title = $derived(kind === "don" ? "Don checklist (putting the exoskeleton on)" : "Doff checklist (taking it off)");

  let note = $state("");
  let skipping = $state(false);
  let skipReason = $state("");
  let error = $state<string | null>(null);
  let skipError = $state<string | null>(null);
  let busy = $state(false);
  let now = $state(Date.now());

  $effect(() => {
    const t = setInterval(() => (now = Date.now()), 1000);
    return () => clearInterval(t);
  });

  /** The timer starts at the first step done (or the checklist's start if none yet). */
  const since = $derived.by(() => {
    if (!cl) return null;
    const first = cl.steps.find((s) => s.done_at !== null)?.done_at;
    return Date.parse(first ?? cl.started_at);
  });
  const elapsed = $derived(cl?.complete && cl.duration_s !== null ? cl.duration_s : since !== null ? (now - since) / 1000 : null);

  async function start(): Promise<void> {
    busy = true;
    error = null;
    const { error: err, response } = await api.POST("/api/v1/sessions/{session_id}/checklists", {
      params: { path: { session_id: st.session.id } },
      body: { kind },
    });
    busy = false;
    if (!response.ok) error = errorText(err);
    await reload();
  }

  async function confirm(step: Schemas["StepPublic"]): Promise<void> {
    if (!cl) return;
    busy = true;
    error = null;
    const { error: err, response } = await api.POST(
      "/api/v1/sessions/{session_id}/checklists/{checklist_id}/steps/{step_key}/confirm",
      { params: { path: { session_id: st.session.id, checklist_id: cl.id, step_key: step.key } }, body: { note: note.trim() === "" ? null : note.trim() } },
    );
    busy = false;
    if (!response.ok) error = errorText(err);
    else note = "";
    await reload();
  }

  async function skip(event: SubmitEvent, step: Schemas["StepPublic"]): Promise<void> {
    event.preventDefault();
    if (!cl) return;
    busy = true;
    skipError = null;
    const { error: err, response } = await api.POST(
      "/api/v1/sessions/{session_id}/checklists/{checklist_id}/steps/{step_key}/skip",
      { params: { path: { session_id: st.session.id, checklist_id: cl.id, step_key: step.key } }, body: { reason: skipReason } },
    );
    busy = false;
    if (!response.ok) {
      skipError = fieldErrors(err).reason ?? errorText(err);
      return;
    }
    skipping = false;
    skipReason = "";
    await reload();
  }

  /** A user's name where the console knows it (the API gives the user id). */
  function name(userId: string | null): string {
    if (userId === null) return "?";
    if (userId === session.user?.id) return session.user.username;
    if (userId === st.session.operator_id) return st.session.operator_username;
    return `user ${userId.slice(0, 8)}`;
  }

  function who(s: Schemas["StepPublic"]): string {
    if (s.done_at === null) return "";
    return `${s.status === "skipped" ? "skipped" : "done"} by ${name(s.done_by)} at ${new Date(s.done_at).toLocaleTimeString()}`;
  }
</script>

<section class="panel" aria-labelledby="cl-h">
  <h2 id="cl-h">{title}</h2>
  {#if !cl}
    <p>The {kind} checklist has not been started.</p>
    <button class="primary" type="button" onclick={start} disabled={busy || closed || !session.can("operator")}>Start the {kind} checklist</button>
    {#if !session.can("operator")}<span class="reason">Needs the operator role.</span>{/if}
  {:else}
    <p class="timer" aria-live="off">
      <strong>{cl.complete ? "Completed in" : "Time since the first step:"}</strong>
      <span class="clock">{elapsed !== null ? clock(elapsed) : "—"}</span>
      <span class="hint">(paper checklist: about {clock(cl.paper_don_time_s)}; template {cl.template_version})</span>
    </p>
    <ol class="steps">
      {#each cl.steps as s (s.key)}
        <li class={`step ${s.status}`} class:next={s.key === cl.next_step} aria-current={s.key === cl.next_step ? "step" : undefined}>
          <span class="mark" aria-hidden="true">{s.status === "confirmed" ? "✓" : s.status === "skipped" ? "⤼" : s.key === cl.next_step ? "▶" : "○"}</span>
          <div class="body">
            <span class="title">{s.title}</span>
            {#if s.safety}<span class="safety">safety</span>{/if}
            <span class="status">{s.status}</span>
            {#if s.done_at}<div class="who">{who(s)}{s.elapsed_s !== null && s.elapsed_s >= 1 ? ` (+${clock(s.elapsed_s)})` : ""}</div>{/if}
            {#if s.note}<div class="who">Note: {s.note}</div>{/if}
            {#if s.skip_reason}<div class="who">Skip reason: {s.skip_reason}</div>{/if}
          </div>
        </li>
      {/each}
    </ol>
    {#if next && !closed}
      <div class="next-box" aria-labelledby="next-h">
        <h3 id="next-h">Next: {next.title}</h3>
        <label for="cl-note">Note (optional)</label>
        <input id="cl-note" bind:value={note} />
        <p class="actions">
          <button class="primary" type="button" onclick={() => next && confirm(next)} disabled={busy || !session.can("operator")}>Confirm “{next.title}”</button>
          <button type="button" onclick={() => (skipping = !skipping)} disabled={!session.can("clinician")} aria-expanded={skipping}>Skip…</button>
          {#if !session.can("clinician")}<span class="reason">Skipping needs the clinician role.</span>{/if}
        </p>
        {#if skipping}
          <form onsubmit={(e) => next && skip(e, next)} novalidate>
            <label for="cl-skip">Why is “{next.title}” skipped? (audited)</label>
            <input id="cl-skip" bind:value={skipReason} required aria-invalid={skipError ? "true" : undefined}
              aria-describedby={skipError ? "err-cl-skip hint-cl-skip" : "hint-cl-skip"} />
            {#if skipError}<p id="err-cl-skip" class="field-error">{skipError}</p>{/if}
            <p id="hint-cl-skip" class="hint">3 to 1000 characters, on one line.</p>
            <p><button type="submit" disabled={busy}>Skip the step</button></p>
          </form>
        {/if}
      </div>
    {/if}
    {#if cl.complete}<p role="status" class="ok">The {kind} checklist is complete.</p>{/if}
  {/if}
  {#if error}<p role="alert" class="field-error">{error}</p>{/if}
  <p><button type="button" onclick={onnext} disabled={!cl?.complete}>{kind === "don" ? "Next: protocol" : "Next: export"}</button></p>
</section>

<style>
  .timer { font-size: 1.05rem; }
  .clock { font-variant-numeric: tabular-nums; font-weight: 700; margin: 0 0.4rem; }
  .hint, .reason { color: var(--muted); font-size: 0.9rem; }
  .steps { list-style: none; padding: 0; margin: 0.5rem 0; }
  .step { display: flex; gap: 0.6rem; padding: 0.35rem 0.5rem; border-bottom: 1px solid var(--line); }
  .step.next { background: #eaf2fb; border-left: 4px solid var(--accent); }
  .mark { width: 1.4rem; text-align: center; font-weight: 700; }
  .confirmed .mark { color: var(--ok); }
  .skipped .mark { color: #8a6d00; }
  .title { font-weight: 600; margin-right: 0.4rem; }
  .safety { font-size: 0.75rem; border: 1px solid var(--alarm-high); color: #a4000f; border-radius: 3px; padding: 0 0.3rem; margin-right: 0.4rem; }
  .status { font-size: 0.85rem; color: var(--muted); }
  .who { font-size: 0.85rem; color: var(--muted); }
  .next-box { border: 1px solid var(--line); border-radius: 6px; padding: 0.5rem 0.8rem; margin-top: 0.5rem; }
  .next-box h3 { margin: 0.2rem 0; font-size: 1rem; }
  .next-box input { width: 100%; max-width: 36rem; }
  .actions { display: flex; gap: 0.5rem; flex-wrap: wrap; align-items: center; }
  .ok { background: #e6f3ea; border-left: 4px solid var(--ok); padding: 0.3rem 0.5rem; }
</style>
