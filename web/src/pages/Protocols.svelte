<script lang="ts">
  // Protocols page (to be built).
</script>

<h1>Protocols</h1>
<p>This page is not built yet.</p>
