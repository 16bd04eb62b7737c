<script lang="ts">
  // Login with the cookie + CSRF flow (to be completed: the one-time password's change).
  import { api, errorText, setCsrfToken } from "../lib/api";
  import { session } from "../lib/session.svelte";

  let username = $state("");
  let password = $state("");
  let error = $state<string | null>(null);
  let busy = $state(false);

  async function submit(event: SubmitEvent): Promise<void> {
    event.preventDefault();
    busy = true;
    error = null;
    const { data, error: err } = await api.POST("/api/v1/auth/login", { body: { username, password } });
    busy = false;
    if (data === undefined) {
      error = errorText(err);
      return;
    }
    setCsrfToken(data.csrf_token);
    session.endedReason = null;
    session.user = data.user;
  }
</script>

<main class="login">
  <h1>LIMPACT console</h1>
  {#if session.endedReason}<p role="status" class="ended">{session.endedReason}</p>{/if}
  <form onsubmit={submit}>
    <label for="username">User name</label>
    <input id="username" autocomplete="username" bind:value={username} required />
    <label for="password">Password</label>
    <input id="password" type="password" autocomplete="current-password" bind:value={password} required />
    {#if error}<p class="field-error" role="alert">{error}</p>{/if}
    <p><button class="primary" type="submit" disabled={busy}>Log in</button></p>
  </form>
</main>

<style>
  .login { max-width: 24rem; margin: 4rem auto; background: #fff; padding: 1.5rem 2rem; border: 1px solid var(--line); border-radius: 6px; }
  .ended { background: #fff4c2; padding: 0.5rem; border-radius: 4px; }
  input { width: 100%; }
</style>
