<script lang="ts">
  // Users page (to be built).
</script>

<h1>Users</h1>
<p>This page is not built yet.</p>
