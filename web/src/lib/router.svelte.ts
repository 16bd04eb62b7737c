// A hash router: the page is the part of location.hash after "#/", so a reload keeps the page
// and the server needs no fallback routes. `route.path` is reactive (Svelte 5 runes).

function current(): string {
  const h = window.location.hash.replace(/^#/, "");
  return h.startsWith("/") ? h : "/";
}

class Route {
  path = $state(current());
  constructor() {
    window.addEventListener("hashchange", () => {
      this.path = current();
    });
  }
  /** The path's segments: "/sessions/abc/fit" -> ["sessions", "abc", "fit"]. */
  get parts(): string[] {
    return this.path.split("?")[0].split("/").filter((p) => p !== "");
  }
  go(path: string): void {
    window.location.hash = path;
  }
}

export const route = new Route();
