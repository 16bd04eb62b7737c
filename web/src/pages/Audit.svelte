<script lang="ts">
  // Audit page (to be built).
</script>

<h1>Audit</h1>
<p>This page is not built yet.</p>
