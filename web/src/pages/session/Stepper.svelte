<script lang="ts">
  // The wizard's stepper: every step, which are done (the server's state), which is open; each
  // is a link, so the user can go back (and forward) at will.
  import { STEPS, type StepKey } from "./steps";

  interface Props {
    sessionId: string;
    current: StepKey;
    done: Record<StepKey, boolean>;
  }
  let { sessionId, current, done }: Props = $props();
</script>

<nav aria-label="Session steps">
  <ol class="stepper">
    {#each STEPS as s, i (s.key)}
      <li class:done={done[s.key]} class:current={current === s.key}>
        <a href={`#/sessions/${sessionId}/${s.key}`} aria-current={current === s.key ? "step" : undefined}>
          <span class="num" aria-hidden="true">{done[s.key] ? "✓" : i + 1}</span>
          <span class="label">{s.label}</span>
          <span class="state">{done[s.key] ? "done" : current === s.key ? "now" : "to do"}</span>
        </a>
      </li>
    {/each}
  </ol>
</nav>

<style>
  .stepper { list-style: none; display: flex; flex-wrap: wrap; gap: 0.3rem; padding: 0; margin: 0 0 1rem; }
  li { flex: 1 1 7rem; }
  a { display: flex; flex-direction: column; align-items: center; padding: 0.4rem 0.3rem; border: 1px solid var(--line); border-radius: 6px; background: #fff; text-decoration: none; color: var(--fg); }
  .num { display: inline-flex; width: 1.6rem; height: 1.6rem; border-radius: 50%; border: 2px solid #767d88; align-items: center; justify-content: center; font-weight: 700; }
  .label { font-weight: 600; }
  .state { font-size: 0.8rem; color: var(--muted); }
  .done .num { background: var(--ok); border-color: var(--ok); color: #fff; }
  .current a { border: 2px solid var(--accent); background: #eaf2fb; }
  .current .state { color: var(--accent); font-weight: 700; }
</style>
