// Who is logged in, and what their role lets the console show and enable. The server still
// enforces every rule (docs/api-roles.md); this only keeps buttons a role cannot use disabled.
//
// It also keeps the login's end in view: the login answer's `expires_at` (absolute) and
// `idle_timeout_s` (since the last request) are kept in sessionStorage with the time of the last
// answered request, so that a reload of the tab still knows when the server will end the login,
// and `session.remainingS` counts down to whichever comes first.
import { api, isNoAnswer, onAuthLost, setCsrfToken, type Schemas } from "./api";

export type Role = Schemas["UserPublic"]["role"];
const ORDER: Role[] = ["viewer", "operator", "clinician", "admin"];
const EXPIRY_KEY = "limpact.expiry";
/** Below this many seconds left the console warns that the login ends. */
export const WARN_BEFORE_S = 180;

interface Expiry {
  /** The absolute end of the login, ms since the epoch. */
  expiresAtMs: number;
  /** The idle timeout, s (0: none known). */
  idleTimeoutS: number;
  /** The last request the server answered with this login, ms since the epoch. */
  lastActivityMs: number;
}

/** The user as the login answer has it; `must_change_password` is read defensively (optional). */
export type LoginUser = Schemas["UserPublic"] & { must_change_password?: boolean };

function loadExpiry(): Expiry | null {
  try {
    const raw = sessionStorage.getItem(EXPIRY_KEY);
    if (raw === null) return null;
    const v = JSON.parse(raw) as Partial<Expiry>;
    if (typeof v.expiresAtMs !== "number" || typeof v.lastActivityMs !== "number") return null;
    return { expiresAtMs: v.expiresAtMs, idleTimeoutS: v.idleTimeoutS ?? 0, lastActivityMs: v.lastActivityMs };
  } catch {
    return null;
  }
}

class Session {
  user = $state<Schemas["UserPublic"] | null>(null);
  /** A user logged in with a one-time password: the console asks for a new one first. */
  pendingUser = $state<LoginUser | null>(null);
  /** Set when the server ended the login (expired, logged out elsewhere): shown on the login page. */
  endedReason = $state<string | null>(null);
  checked = $state(false);
  expiry = $state<Expiry | null>(loadExpiry());
  /** The clock of the countdown (ms), ticked once a second while someone is logged in. */
  now = $state(Date.now());
  private timer: ReturnType<typeof setInterval> | null = null;

  constructor() {
    onAuthLost(() => {
      if (this.user !== null) this.endedReason = "Your session has expired: log in again.";
      this.clear();
    });
    api.use({
      onResponse: ({ response, request }) => {
        // Every answered request with the login moves the idle deadline on.
        if (response.status !== 401 && !isNoAnswer(response) && !request.url.includes("/auth/")) this.touch();
        return response;
      },
    });
    if (typeof window !== "undefined") {
      this.timer = setInterval(() => {
        this.now = Date.now();
      }, 1000);
    }
  }

  /** Seconds until the server ends the login (the earlier of the absolute and the idle end). */
  get remainingS(): number | null {
    const e = this.expiry;
    if (e === null || this.user === null) return null;
    let end = e.expiresAtMs;
    if (e.idleTimeoutS > 0) end = Math.min(end, e.lastActivityMs + e.idleTimeoutS * 1000);
    return Math.max(0, (end - this.now) / 1000);
  }

  /** True when the idle timeout (not the login's absolute end) comes first: a request helps. */
  get idleBound(): boolean {
    const e = this.expiry;
    return e !== null && e.idleTimeoutS > 0 && e.lastActivityMs + e.idleTimeoutS * 1000 < e.expiresAtMs;
  }

  /** True when the logged-in user's role is ``role`` or higher (viewer < operator < clinician < admin). */
  can(role: Role): boolean {
    return this.user !== null && ORDER.indexOf(this.user.role) >= ORDER.indexOf(role);
  }

  /** Take a login answer: the CSRF token, the user (or the pending password change), the end. */
  accept(data: Schemas["LoginResponse"]): void {
    setCsrfToken(data.csrf_token);
    this.endedReason = null;
    const expiresAtMs = Date.parse(data.expires_at);
    this.expiry = {
      expiresAtMs: Number.isFinite(expiresAtMs) ? expiresAtMs : Date.now() + 8 * 3600_000,
      idleTimeoutS: data.idle_timeout_s,
      lastActivityMs: Date.now(),
    };
    sessionStorage.setItem(EXPIRY_KEY, JSON.stringify(this.expiry));
    this.setUser(data.user);
    this.checked = true;
  }

  private setUser(user: LoginUser | null): void {
    if (user !== null && user.must_change_password === true) {
      this.pendingUser = user;
      this.user = null;
    } else {
      this.pendingUser = null;
      this.user = user;
    }
  }

  touch(): void {
    if (this.expiry === null) return;
    this.expiry = { ...this.expiry, lastActivityMs: Date.now() };
    sessionStorage.setItem(EXPIRY_KEY, JSON.stringify(this.expiry));
  }

  async refresh(): Promise<void> {
    const { data, response } = await api.GET("/api/v1/auth/me");
    if (isNoAnswer(response)) {
      this.checked = true; // no answer is not a logout: keep who is logged in
      return;
    }
    this.setUser((data as LoginUser | undefined) ?? null);
    if (data !== undefined) this.touch();
    this.checked = true;
  }

  private clear(): void {
    this.user = null;
    this.pendingUser = null;
    this.expiry = null;
    sessionStorage.removeItem(EXPIRY_KEY);
    setCsrfToken(null);
  }

  async logout(): Promise<void> {
    await api.POST("/api/v1/auth/logout");
    this.clear();
  }
}

export const session = new Session();

/** "2 min", "45 s": a countdown in words. */
export function formatRemaining(s: number): string {
  if (s >= 90) return `${Math.round(s / 60)} min`;
  return `${Math.ceil(s)} s`;
}
