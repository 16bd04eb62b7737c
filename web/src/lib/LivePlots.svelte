<script lang="ts">
  // Live plots of reference vs measured angle and torque per joint (to be built).
</script>

<p>Live plots are not built yet.</p>
