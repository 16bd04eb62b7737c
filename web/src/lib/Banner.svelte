<script lang="ts">
  // The safety banner (to be built): controller state, faults, STOP.
</script>

<header class="banner" aria-label="Safety"><strong>LIMPACT</strong></header>
