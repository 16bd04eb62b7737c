<script lang="ts">
  // The console's shell: the safety banner (always on top, on every page once logged in), the
  // navigation, and the page the hash names.
  import { onMount } from "svelte";
  import Banner from "./lib/Banner.svelte";
  import SessionExpiry from "./lib/ui/SessionExpiry.svelte";
  import { route } from "./lib/router.svelte";
  import { session } from "./lib/session.svelte";
  import Login from "./pages/Login.svelte";
  import Home from "./pages/Home.svelte";
  import Patients from "./pages/Patients.svelte";
  import SessionWizard from "./pages/SessionWizard.svelte";
  import Protocols from "./pages/Protocols.svelte";
  import Results from "./pages/Results.svelte";
  import Station from "./pages/Station.svelte";
  import Stations from "./pages/Stations.svelte";
  import Viewer from "./pages/Viewer.svelte";
  import Users from "./pages/Users.svelte";
  import Audit from "./pages/Audit.svelte";

  onMount(() => {
    void session.refresh();
  });

  const nav: { path: string; label: string; role: "viewer" | "operator" | "clinician" | "admin" }[] = [
    { path: "/", label: "Overview", role: "viewer" },
    { path: "/patients", label: "Patients", role: "viewer" },
    { path: "/sessions", label: "Sessions", role: "viewer" },
    { path: "/protocols", label: "Protocols", role: "viewer" },
    { path: "/results", label: "Results", role: "viewer" },
    { path: "/station", label: "Station", role: "viewer" },
    { path: "/stations", label: "Stations", role: "viewer" },
    { path: "/viewer", label: "3D view", role: "viewer" },
    { path: "/users", label: "Users", role: "admin" },
    { path: "/audit", label: "Audit log", role: "clinician" },
  ];
  const top = $derived(route.parts[0] ?? "");
</script>

{#if !session.checked}
  <main class="loading"><p>Loading the console…</p></main>
{:else if session.user === null}
  <Login />
{:else}
  <Banner />
  <SessionExpiry />
  <div class="shell">
    <nav aria-label="Main">
      <ul>
        {#each nav.filter((n) => session.can(n.role)) as n (n.path)}
          <li>
            <a href={`#${n.path}`} aria-current={`/${top}` === n.path ? "page" : undefined}>{n.label}</a>
          </li>
        {/each}
      </ul>
      <p class="who">{session.user.username} ({session.user.role})</p>
      <button onclick={() => session.logout()}>Log out</button>
    </nav>
    <main>
      {#if top === ""}
        <Home />
      {:else if top === "patients"}
        <Patients />
      {:else if top === "sessions"}
        <SessionWizard />
      {:else if top === "protocols"}
        <Protocols />
      {:else if top === "results"}
        <Results />
      {:else if top === "station"}
        <Station />
      {:else if top === "stations"}
        <Stations />
      {:else if top === "viewer"}
        <Viewer />
      {:else if top === "users"}
        <Users />
      {:else if top === "audit"}
        <Audit />
      {:else}
        <h1>Page not found</h1>
        <p>There is no page <code>{route.path}</code>. <a href="#/">Back to the overview</a>.</p>
      {/if}
    </main>
  </div>
{/if}

<style>
  .shell { display: grid; grid-template-columns: 12rem 1fr; min-height: calc(100vh - 6rem); }
  nav { background: #1f2a36; color: #fff; padding: 1rem 0.75rem; }
  nav ul { list-style: none; margin: 0; padding: 0; }
  nav a { display: block; color: #fff; text-decoration: none; padding: 0.35rem 0.5rem; border-radius: 4px; }
  nav a[aria-current="page"] { background: #3b4d62; font-weight: 700; }
  nav a:hover { background: #2d3c4d; }
  .who { font-size: 0.9rem; color: #d8dee6; margin-top: 1.5rem; }
  main { padding: 1rem 1.5rem; min-width: 0; }
  .loading { padding: 2rem; }
</style>
