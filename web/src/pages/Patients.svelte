<script lang="ts">
  // Patients page (to be built).
</script>

<h1>Patients</h1>
<p>This page is not built yet.</p>
