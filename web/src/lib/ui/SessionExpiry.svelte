<script lang="ts">
  // The login's end in view: a line "Your session ends in 2 min" once fewer than
  // WARN_BEFORE_S seconds are left (the earlier of the login's absolute end and its idle
  // timeout), with a button that keeps the login alive when the idle timeout is the nearer end
  // (any answered request resets the idle timer; the absolute end cannot be moved). At zero
  // the console asks the server, which answers 401: the login page then says that the session
  // has expired.
  import { formatRemaining, session, WARN_BEFORE_S } from "../session.svelte";

  const left = $derived(session.remainingS);
  let asked = false;

  $effect(() => {
    if (left !== null && left <= 0 && !asked) {
      asked = true;
      void session.refresh();
    }
  });

  async function keep(): Promise<void> {
    await session.refresh();
  }
</script>

{#if left !== null && left <= WARN_BEFORE_S}
  <div class="expiry" role="status" aria-live="polite">
    <strong>Your session ends in {formatRemaining(left)}.</strong>
    {#if session.idleBound}
      It ends for want of activity: any action keeps it.
      <button type="button" onclick={keep}>Stay logged in</button>
    {:else}
      The login's time is up then: save your work; you will need to log in again.
    {/if}
  </div>
{/if}

<style>
  .expiry { background: #fff4c2; border-bottom: 2px solid #8a6d00; padding: 0.4rem 1rem; display: flex; gap: 0.6rem; align-items: center; flex-wrap: wrap; }
  .expiry button { padding: 0.15rem 0.6rem; }
</style>
