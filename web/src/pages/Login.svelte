<script lang="ts">
  // Login with the cookie + CSRF flow. A first login with a one-time password (the server's
  // `must_change_password`) asks for a new password: the change ends every session of the user,
  // so the console then logs in again with the new password and carries on.
  import { api, errorText, fieldErrors } from "../lib/api";
  import { session } from "../lib/session.svelte";

  let username = $state("");
  let password = $state("");
  let error = $state<string | null>(null);
  let busy = $state(false);

  let newPassword = $state("");
  let repeat = $state("");
  let changeErrors = $state<Record<string, string>>({});

  async function login(name: string, pw: string): Promise<boolean> {
    const { data, error: err, response } = await api.POST("/api/v1/auth/login", {
      body: { username: name, password: pw },
    });
    if (data === undefined) {
      const retry = response.headers.get("Retry-After");
      error = errorText(err) + (retry ? ` (try again in ${retry} s)` : "");
      return false;
    }
    session.accept(data);
    return true;
  }

  async function submit(event: SubmitEvent): Promise<void> {
    event.preventDefault();
    busy = true;
    error = null;
    await login(username, password);
    busy = false;
  }

  async function change(event: SubmitEvent): Promise<void> {
    event.preventDefault();
    changeErrors = {};
    error = null;
    if (newPassword !== repeat) {
      changeErrors = { repeat: "The two new passwords differ: type the same one twice." };
      return;
    }
    if (newPassword === password) {
      changeErrors = { new_password: "Choose a password other than the one-time password." };
      return;
    }
    busy = true;
    const { error: err, response } = await api.POST("/api/v1/auth/me/password", {
      body: { current_password: password, new_password: newPassword },
    });
    if (!response.ok) {
      busy = false;
      const fields = fieldErrors(err);
      changeErrors = Object.keys(fields).length > 0 ? fields : { form: errorText(err) };
      return;
    }
    // The change ended every session of the user: log in again with the new password.
    const name = session.pendingUser?.username ?? username;
    password = newPassword;
    newPassword = "";
    repeat = "";
    const ok = await login(name, password);
    busy = false;
    if (!ok) error = `The password was changed, but the new login failed: ${error ?? ""}`;
  }
</script>

<main class="login">
  <h1>LIMPACT console</h1>
  {#if session.endedReason}<p role="status" class="ended"><strong>{session.endedReason}</strong></p>{/if}
  {#if session.pendingUser}
    <h2>Choose a new password</h2>
    <p>
      {session.pendingUser.username}, you logged in with a one-time password. Choose your own
      before you go on; every other login of yours ends with the change.
    </p>
    <form onsubmit={change} novalidate>
      <label for="current-password">Current (one-time) password</label>
      <input id="current-password" type="password" autocomplete="current-password" bind:value={password} required
        aria-invalid={changeErrors.current_password ? "true" : undefined} aria-describedby="err-current" />
      {#if changeErrors.current_password}<p id="err-current" class="field-error">{changeErrors.current_password}</p>{/if}
      <label for="new-password">New password</label>
      <input id="new-password" type="password" autocomplete="new-password" bind:value={newPassword} required
        aria-invalid={changeErrors.new_password ? "true" : undefined} aria-describedby="err-new" />
      {#if changeErrors.new_password}<p id="err-new" class="field-error">{changeErrors.new_password}</p>{/if}
      <label for="repeat-password">Repeat the new password</label>
      <input id="repeat-password" type="password" autocomplete="new-password" bind:value={repeat} required
        aria-invalid={changeErrors.repeat ? "true" : undefined} aria-describedby="err-repeat" />
      {#if changeErrors.repeat}<p id="err-repeat" class="field-error">{changeErrors.repeat}</p>{/if}
      {#if changeErrors.form}<p class="field-error" role="alert">{changeErrors.form}</p>{/if}
      {#if error}<p class="field-error" role="alert">{error}</p>{/if}
      <p><button class="primary" type="submit" disabled={busy}>Change the password and continue</button></p>
    </form>
  {:else}
    <form onsubmit={submit}>
      <!-- A refused login marks both fields: the server does not say which of the two is wrong
           (that would tell a stranger which user names exist). -->
      <label for="username">User name</label>
      <input id="username" autocomplete="username" bind:value={username} required
        aria-invalid={error ? "true" : undefined} aria-describedby={error ? "login-error" : undefined} />
      <label for="password">Password</label>
      <input id="password" type="password" autocomplete="current-password" bind:value={password} required
        aria-invalid={error ? "true" : undefined} aria-describedby={error ? "login-error" : undefined} />
      {#if error}<p id="login-error" class="field-error" role="alert">{error}</p>{/if}
      <p><button class="primary" type="submit" disabled={busy}>Log in</button></p>
    </form>
  {/if}
</main>

<style>
  .login { max-width: 26rem; margin: 4rem auto; background: #fff; padding: 1.5rem 2rem; border: 1px solid var(--line); border-radius: 6px; }
  .ended { background: #fff4c2; padding: 0.5rem; border-radius: 4px; border-left: 4px solid #8a6d00; }
  input { width: 100%; }
  h2 { font-size: 1.15rem; }
</style>
