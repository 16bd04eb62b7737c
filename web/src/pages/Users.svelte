<script lang="ts">
  // User management (admin only): the accounts, a new account with its initial password, a
  // change of role, deactivation and reactivation (PATCH /users/{id}). Every refusal of the API
  // is shown at its field or on its row.
  import { api, errorText, fieldErrors, type Schemas } from "../lib/api";
  import { session } from "../lib/session.svelte";

  type User = Schemas["UserPublic"];
  type Role = User["role"];
  const ROLES: Role[] = ["viewer", "operator", "clinician", "admin"];

  let users = $state<User[]>([]);
  let loadError = $state<string | null>(null);
  let status = $state<string | null>(null);

  let username = $state("");
  let role = $state<Role>("operator");
  let password = $state("");
  let createErrors = $state<Record<string, string>>({});
  let creating = $state(false);

  /** The role chosen in each row's select (applied with its button). */
  let chosen = $state<Record<string, Role>>({});
  let rowErrors = $state<Record<string, string>>({});
  let rowBusy = $state<string | null>(null);

  async function load(): Promise<void> {
    const { data, error } = await api.GET("/api/v1/users", { params: { query: { limit: 200 } } });
    if (data === undefined) {
      loadError = errorText(error);
      return;
    }
    loadError = null;
    users = data.data;
    chosen = Object.fromEntries(users.map((u) => [u.id, u.role]));
  }

  $effect(() => {
    if (session.can("admin")) void load();
  });

  /** The server marks an account made here "must change password" (when it says so). */
  function mustChange(u: User): boolean | undefined {
    const v = (u as User & { must_change_password?: boolean }).must_change_password;
    return typeof v === "boolean" ? v : undefined;
  }
  const showMustChange = $derived(users.some((u) => mustChange(u) !== undefined));

  async function create(event: SubmitEvent): Promise<void> {
    event.preventDefault();
    creating = true;
    status = null;
    const { data, error, response } = await api.POST("/api/v1/users", { body: { username, role, password } });
    creating = false;
    if (data === undefined) {
      createErrors = response.status === 422 ? fieldErrors(error) : { "": errorText(error) };
      if (response.status === 409) createErrors = { username: errorText(error) };
      return;
    }
    createErrors = {};
    const must = mustChange(data);
    status = `Created “${data.username}” as ${data.role}.${must ? " They must change the password at their first login." : ""}`;
    username = "";
    password = "";
    await load();
  }

  async function patch(u: User, change: Schemas["UserUpdate"], done: string): Promise<void> {
    rowBusy = u.id;
    status = null;
    const { data, error } = await api.PATCH("/api/v1/users/{user_id}", { params: { path: { user_id: u.id } }, body: change });
    rowBusy = null;
    if (data === undefined) {
      rowErrors = { ...rowErrors, [u.id]: errorText(error) };
      return;
    }
    const { [u.id]: _, ...rest } = rowErrors;
    rowErrors = rest;
    status = done.replace("{name}", data.username).replace("{role}", data.role);
    await load();
  }

  const err = (k: string): string | undefined => createErrors[k];
</script>

<h1>Users</h1>
{#if !session.can("admin")}
  <p role="alert">Admins only: your role ({session.user?.role}) cannot manage user accounts.</p>
{:else}
  {#if status}<p class="status" role="status">{status}</p>{/if}
  <section class="panel">
    <h2>New user</h2>
    <form class="create" onsubmit={create} novalidate>
      <div>
        <label for="u-name">User name</label>
        <input id="u-name" autocomplete="off" bind:value={username} aria-invalid={err("username") ? "true" : undefined} aria-describedby={err("username") ? "u-name-err u-name-hint" : "u-name-hint"} />
        {#if err("username")}<p class="field-error" id="u-name-err">{err("username")}</p>{/if}
        <p class="hint" id="u-name-hint">2–64 characters: a–z 0–9 _ . - (lower case, starting with a letter or digit)</p>
      </div>
      <div>
        <label for="u-role">Role</label>
        <select id="u-role" bind:value={role}>
          {#each ROLES as r (r)}<option value={r}>{r}</option>{/each}
        </select>
        {#if err("role")}<p class="field-error">{err("role")}</p>{/if}
      </div>
      <div>
        <label for="u-pw">Initial password</label>
        <input id="u-pw" type="password" autocomplete="new-password" bind:value={password} aria-invalid={err("password") ? "true" : undefined} aria-describedby={err("password") ? "u-pw-err u-pw-hint" : "u-pw-hint"} />
        {#if err("password")}<p class="field-error" id="u-pw-err">{err("password")}</p>{/if}
        <p class="hint" id="u-pw-hint">Give it to the person; they change it.</p>
      </div>
      <div class="go"><button class="primary" type="submit" disabled={creating}>{creating ? "Creating…" : "Create user"}</button></div>
      {#if err("")}<p class="field-error" role="alert">{err("")}</p>{/if}
    </form>
  </section>

  {#if loadError}
    <p role="alert" class="field-error">The users cannot be loaded: {loadError}</p>
  {:else}
    <table>
      <caption class="visually-hidden">User accounts</caption>
      <thead>
        <tr>
          <th scope="col">User name</th><th scope="col">Role</th><th scope="col">State</th>
          {#if showMustChange}<th scope="col">Password</th>{/if}
          <th scope="col">Created</th><th scope="col">Actions</th>
        </tr>
      </thead>
      <tbody>
        {#each users as u (u.id)}
          <tr class:inactive={!u.is_active}>
            <th scope="row">{u.username}{u.id === session.user?.id ? " (you)" : ""}</th>
            <td>
              <label class="visually-hidden" for={`role-${u.id}`}>Role of {u.username}</label>
              <select id={`role-${u.id}`} bind:value={chosen[u.id]}>
                {#each ROLES as r (r)}<option value={r}>{r}</option>{/each}
              </select>
              <button
                type="button"
                disabled={chosen[u.id] === u.role || rowBusy === u.id}
                onclick={() => patch(u, { role: chosen[u.id] }, "“{name}” is now {role}.")}
                aria-label={`Apply the role of ${u.username}`}>Apply</button
              >
            </td>
            <td>{u.is_active ? "active" : "deactivated"}</td>
            {#if showMustChange}<td>{mustChange(u) ? "must change" : "set"}</td>{/if}
            <td>{new Date(u.created_at).toLocaleDateString()}</td>
            <td>
              {#if u.is_active}
                <button type="button" disabled={rowBusy === u.id} onclick={() => patch(u, { is_active: false }, "“{name}” is deactivated: they cannot log in.")} aria-label={`Deactivate ${u.username}`}>Deactivate</button>
              {:else}
                <button type="button" disabled={rowBusy === u.id} onclick={() => patch(u, { is_active: true }, "“{name}” is active again.")} aria-label={`Reactivate ${u.username}`}>Reactivate</button>
              {/if}
              {#if rowErrors[u.id]}<p class="field-error" role="alert">{rowErrors[u.id]}</p>{/if}
            </td>
          </tr>
        {/each}
      </tbody>
    </table>
  {/if}
{/if}

<style>
  .create { display: flex; flex-wrap: wrap; gap: 0 1.2rem; align-items: flex-start; }
  .create p.field-error[role="alert"] { flex-basis: 100%; }
  .go { padding-top: 2rem; }
  .hint { color: var(--muted); font-size: 0.88rem; margin: 0.15rem 0 0; }
  .status { background: #e3f4e8; border: 1px solid var(--ok); padding: 0.5rem 0.7rem; border-radius: 4px; }
  tr.inactive th, tr.inactive td { color: var(--muted); }
  tbody th { font-weight: 600; }
  h2 { margin-top: 0; font-size: 1.1rem; }
</style>
