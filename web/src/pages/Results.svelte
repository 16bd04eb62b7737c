<script lang="ts">
  // Results page (to be built).
</script>

<h1>Results</h1>
<p>This page is not built yet.</p>
