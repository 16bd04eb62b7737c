// Who created a protocol version: the API gives the user's id. An admin may list the users, so
// the names are looked up once; others see their own name and a short id for anyone else.
import { api } from "../../lib/api";
import { session } from "../../lib/session.svelte";

class Creators {
  names = $state<Record<string, string>>({});
  loaded = false;
}
const creators = new Creators();

export async function loadCreators(ids: (string | null)[]): Promise<void> {
  if (creators.loaded || !session.can("admin") || ids.every((i) => i === null)) return;
  creators.loaded = true;
  const { data } = await api.GET("/api/v1/users", { params: { query: { limit: 200 } } });
  if (data !== undefined) creators.names = Object.fromEntries(data.data.map((u) => [u.id, u.username]));
}

export function creatorName(id: string | null): string {
  if (id === null) return "—";
  if (session.user !== null && id === session.user.id) return `${session.user.username} (you)`;
  return creators.names[id] ?? `user ${id.slice(0, 8)}`;
}
