<script lang="ts">
  // Home page (to be built).
</script>

<h1>Home</h1>
<p>This page is not built yet.</p>
