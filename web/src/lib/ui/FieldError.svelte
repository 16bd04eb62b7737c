<script lang="ts">
  // The API's 422 message of one field, shown under the field (its id is the input's
  // aria-describedby target: `err-<id>`).
  interface Props {
    id: string;
    errors: Record<string, string>;
    /** The field's dotted path in the request body. */
    field: string;
  }
  let { id, errors, field }: Props = $props();
</script>

{#if errors[field]}<p id={`err-${id}`} class="field-error">{errors[field]}</p>{/if}
