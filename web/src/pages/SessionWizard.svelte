<script lang="ts">
  // SessionWizard page (to be built).
</script>

<h1>SessionWizard</h1>
<p>This page is not built yet.</p>
