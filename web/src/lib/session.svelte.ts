// Who is logged in, and what their role lets the console show and enable. The server still
// enforces every rule (docs/api-roles.md); this only keeps buttons a role cannot use disabled.
import { api, onAuthLost, setCsrfToken, type Schemas } from "./api";

export type Role = Schemas["UserPublic"]["role"];
const ORDER: Role[] = ["viewer", "operator", "clinician", "admin"];

class Session {
  user = $state<Schemas["UserPublic"] | null>(null);
  /** Set when the server ended the login (expired, logged out elsewhere): shown on the login page. */
  endedReason = $state<string | null>(null);
  checked = $state(false);

  constructor() {
    onAuthLost(() => {
      if (this.user !== null) this.endedReason = "Your session has expired: log in again.";
      this.user = null;
      setCsrfToken(null);
    });
  }

  /** True when the logged-in user's role is ``role`` or higher (viewer < operator < clinician < admin). */
  can(role: Role): boolean {
    return this.user !== null && ORDER.indexOf(this.user.role) >= ORDER.indexOf(role);
  }

  async refresh(): Promise<void> {
    const { data } = await api.GET("/api/v1/auth/me");
    this.user = data ?? null;
    this.checked = true;
  }

  async logout(): Promise<void> {
    await api.POST("/api/v1/auth/logout");
    setCsrfToken(null);
    this.user = null;
  }
}

export const session = new Session();
