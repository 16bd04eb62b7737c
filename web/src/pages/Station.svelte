<script lang="ts">
  // Station page (to be built).
</script>

<h1>Station</h1>
<p>This page is not built yet.</p>
