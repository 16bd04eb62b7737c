<script lang="ts">
  // Step 7: export and close. The export (`POST /sessions/{id}/export`, clinician) is read
  // through the body's reader to show the bytes received; the bundle is then offered as a
  // blob-URL download link named as the server's Content-Disposition says. Closing needs a
  // reason when the doff checklist is not complete.
  import { onDestroy } from "svelte";
  import { api, csrfToken, errorText, fieldErrors } from "../../lib/api";
  import { session } from "../../lib/session.svelte";
  import { checklist, type SessionState } from "./steps";

  interface Props {
    st: SessionState;
    reload: () => Promise<void>;
  }
  let { st, reload }: Props = $props();

  let csv = $state(false);
  let received = $state(0);
  let total = $state<number | null>(null);
  let exporting = $state(false);
  let error = $state<string | null>(null);
  let url = $state<string | null>(null);
  let filename = $state("session.zip");
  let sha = $state<string | null>(null);
  let closeReason = $state("");
  let closeError = $state<string | null>(null);
  let closing = $state(false);

  const doffed = $derived(checklist(st, "doff")?.complete === true);
  const closed = $derived(st.session.status === "closed");

  /** The file name of a Content-Disposition header (filename*=UTF-8'' or filename=). */
  function dispositionName(h: string | null): string | null {
    if (!h) return null;
    const star = /filename\*=(?:UTF-8'')?([^;]+)/i.exec(h);
    if (star) return decodeURIComponent(star[1].trim().replace(/^"|"$/g, ""));
    const plain = /filename="?([^";]+)"?/i.exec(h);
    return plain ? plain[1].trim() : null;
  }

  async function exportBundle(): Promise<void> {
    exporting = true;
    error = null;
    received = 0;
    total = null;
    if (url) URL.revokeObjectURL(url);
    url = null;
    try {
      const headers: Record<string, string> = { "Content-Type": "application/json" };
      const token = csrfToken();
      if (token) headers["X-CSRF-Token"] = token;
      const res = await fetch(`/api/v1/sessions/${st.session.id}/export`, {
        method: "POST",
        credentials: "same-origin",
        headers,
        body: JSON.stringify({ csv }),
      });
      if (!res.ok) {
        let detail: unknown = await res.text();
        try {
          detail = JSON.parse(detail as string);
        } catch {
          /* plain text */
        }
        error = `The export failed (${res.status}): ${errorText(detail)}`;
        if (res.status === 401) void session.refresh();
        return;
      }
      const len = res.headers.get("Content-Length");
      total = len ? Number(len) : null;
      filename = dispositionName(res.headers.get("Content-Disposition")) ?? `session-${st.session.id}.zip`;
      sha = res.headers.get("X-Bundle-SHA256");
      const chunks: Uint8Array[] = [];
      const reader = res.body?.getReader();
      if (!reader) throw new Error("the browser gave no body reader");
      for (;;) {
        const { done, value } = await reader.read();
        if (done) break;
        chunks.push(value);
        received += value.byteLength;
      }
      const blob = new Blob(chunks as BlobPart[], { type: res.headers.get("Content-Type") ?? "application/zip" });
      url = URL.createObjectURL(blob);
    } catch (e) {
      error = `The export failed: ${e instanceof Error ? e.message : String(e)}`;
    } finally {
      exporting = false;
    }
  }

  async function close(event: SubmitEvent): Promise<void> {
    event.preventDefault();
    closing = true;
    closeError = null;
    const { error: err, response } = await api.POST("/api/v1/sessions/{session_id}/close", {
      params: { path: { session_id: st.session.id } },
      body: closeReason.trim() ? { reason: closeReason.trim() } : {},
    });
    closing = false;
    if (!response.ok) {
      closeError = fieldErrors(err).reason ?? errorText(err);
      return;
    }
    await reload();
  }

  onDestroy(() => {
    if (url) URL.revokeObjectURL(url);
  });

  const kib = (n: number): string => (n >= 1048576 ? `${(n / 1048576).toFixed(2)} MiB` : `${(n / 1024).toFixed(1)} kB`);
  const pct = $derived(total ? Math.min(100, (100 * received) / total) : null);
</script>

<div class="cols">
  <section class="panel" aria-labelledby="export-h">
    <h2 id="export-h">Export</h2>
    <p>A BIDS-Motion bundle of the session: the trials' data as Parquet and a SHA-256 manifest.</p>
    <label class="inline"><input type="checkbox" bind:checked={csv} /> also a CSV of the full-rate data per trial</label>
    <p class="actions">
      <button class="primary" type="button" onclick={exportBundle} disabled={exporting || !session.can("clinician")}>{exporting ? "Exporting…" : "Export the session"}</button>
      {#if !session.can("clinician")}<span class="reason">Exporting needs the clinician role.</span>{/if}
    </p>
    {#if exporting || received > 0}
      <label for="export-progress">Received {kib(received)}{total ? ` of ${kib(total)}` : ""}</label>
      <progress id="export-progress" max="100" value={pct ?? undefined}>{pct !== null ? `${pct.toFixed(0)} %` : kib(received)}</progress>
    {/if}
    {#if url}
      <p role="status" class="ok">
        The bundle is ready: <a href={url} download={filename}>Save {filename}</a> ({kib(received)}).
        {#if sha}<br /><span class="sha">SHA-256 {sha}</span>{/if}
      </p>
    {/if}
    {#if error}<p role="alert" class="field-error">{error}</p>{/if}
  </section>

  <section class="panel" aria-labelledby="close-h">
    <h2 id="close-h">Close the session</h2>
    {#if closed}
      <p role="status" class="ok">The session was closed {st.session.closed_at ? new Date(st.session.closed_at).toLocaleString() : ""}.</p>
      <p><a href="#/sessions">Back to the sessions</a></p>
    {:else}
      <form onsubmit={close} novalidate>
        <p>{doffed ? "The doff checklist is complete." : "The doff checklist is not complete: closing needs a reason (audited)."}</p>
        <label for="close-reason">Reason{doffed ? " (optional)" : ""}</label>
        <input id="close-reason" bind:value={closeReason} required={!doffed} aria-invalid={closeError ? "true" : undefined}
          aria-describedby={closeError ? "err-close-reason hint-close-reason" : "hint-close-reason"} />
        {#if closeError}<p id="err-close-reason" role="alert" class="field-error">{closeError}</p>{/if}
        <p id="hint-close-reason" class="reason">{doffed ? "Optional; at most 4000 characters." : "Needed: why the doff checklist is not complete (up to 4000 characters)."}</p>
        <p><button class="primary" type="submit" disabled={closing || !session.can("operator")}>Close the session</button></p>
      </form>
    {/if}
  </section>
</div>

<style>
  .cols { display: grid; grid-template-columns: 1fr 1fr; gap: 1rem; align-items: start; }
  @media (max-width: 900px) { .cols { grid-template-columns: 1fr; } }
  .inline { font-weight: 400; display: flex; gap: 0.4rem; align-items: center; }
  .actions { display: flex; gap: 0.5rem; align-items: center; flex-wrap: wrap; }
  .reason { color: var(--muted); font-size: 0.9rem; }
  progress { width: 100%; height: 1.2rem; }
  .ok { background: #e6f3ea; border-left: 4px solid var(--ok); padding: 0.4rem 0.6rem; }
  .sha { font-family: monospace; font-size: 0.8rem; word-break: break-all; }
  input#close-reason { width: 100%; }
</style>
