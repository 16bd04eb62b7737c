<script lang="ts">
  // Viewer page (to be built).
</script>

<h1>Viewer</h1>
<p>This page is not built yet.</p>
