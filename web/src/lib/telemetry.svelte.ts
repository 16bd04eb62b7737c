// The console's one telemetry connection: a WebSocket to /api/v1/stream (wire format:
// stream.ts, docs/console.md) shared by every component. Reactive state for the banner and the
// pages (connected, hello, the latest state message, frames/s, dropped frames), frame listeners
// for the live plots (`onFrame`), reconnection with backoff (250 ms .. 2 s) without a reload,
// and a watchdog: no message for 0.75 s means "connection to the console lost".
//
// The end-to-end latency of every drawn frame (wall clock now minus the wall-clock time of the
// newest sample drawn) is kept for the last 1000 draws; `window.__limpactTelemetry` exposes a
// read-only summary (for the telemetry benchmark and for debugging).
import { session } from "./session.svelte";
import {
  decodeFrame,
  parseMessage,
  type HelloMessage,
  type SampleFrame,
  type StateMessage,
  type SubscribeMessage,
} from "./stream";

/** No message for this long: the connection counts as lost (ms). State messages come at 10 Hz,
 *  so this is 7 missed in a row; with the 50 ms check the alarm shows within 0.9 s of the last
 *  message (the brief: within 1 s of the server stopping). */
export const WATCHDOG_MS = 750;
/** Reconnection backoff (ms): doubles from the first to the last. */
export const BACKOFF_MS = [250, 500, 1000, 2000] as const;
/** Controller heartbeat older than this (aged client-side between messages): not responding (s). */
export const HEARTBEAT_STALE_S = 0.3;
/** Heartbeat older than this (controller's or the server's): late, a medium alarm (s). */
export const HEARTBEAT_LATE_S = 0.05;
const LATENCY_KEEP = 1000;
/** Frame rates asked for, by load level: when frames arrive late (the browser cannot keep up,
 *  the state messages would queue behind them) the console asks for fewer. */
export const FPS_LEVELS = [60, 30, 15, 8] as const;
/** Frames arriving later than this (s) step the rate down; below LAG_OK_S for 3 s step it up. */
const LAG_HIGH_S = 0.25;
const LAG_OK_S = 0.08;

export type FrameListener = (frame: SampleFrame, hello: HelloMessage) => void;

interface Listener {
  fn: FrameListener;
  /** Channel names wanted (null: all). */
  channels: string[] | null;
  maxRows: number | null;
}

function quantile(sorted: number[], q: number): number | null {
  if (sorted.length === 0) return null;
  const i = Math.min(sorted.length - 1, Math.max(0, Math.round(q * (sorted.length - 1))));
  return sorted[i];
}

class Telemetry {
  /** The socket is open and a message arrived within the watchdog's 1 s. */
  connected = $state(false);
  hello = $state<HelloMessage | null>(null);
  state = $state<StateMessage | null>(null);
  /** Date.now() (ms) of the last message of any kind; 0 before the first. */
  lastMessageAt = $state(0);
  /** Date.now() (ms) when the latest state message arrived. */
  stateAt = $state(0);
  /** A clock for ageing values between messages (ms, updated every 50 ms). */
  now = $state(Date.now());
  framesPerS = $state(0);
  droppedTotal = $state(0);
  /** Why the last connection ended or failed, in words (null while connected). */
  lastProblem = $state<string | null>(null);
  /** The last error message the server sent about our subscription. */
  lastServerError = $state<string | null>(null);

  /** Date.now() (ms) when start() was called. */
  startedAt = 0;
  private ws: WebSocket | null = null;
  private listeners = new Set<Listener>();
  private attempt = 0;
  private reconnectTimer: ReturnType<typeof setTimeout> | null = null;
  private tickTimer: ReturnType<typeof setInterval> | null = null;
  private running = false;
  private framesThisSecond = 0;
  private fpsWindowStart = Date.now();
  private latencies: number[] = [];
  /** Connections opened again after a loss (not the first). */
  reconnects = 0;
  private latencyNext = 0;
  frames = 0;
  /** How late the newest sample of the last frame arrived (s): wall clock minus its time. */
  arrivalLagS = NaN;
  /** Index into FPS_LEVELS of the rate asked for. */
  fpsLevel = $state(0);
  private lagOkSince = 0;
  private levelChangedAt = 0;

  /** Start the connection (idempotent): the banner does it once logged in. */
  start(): void {
    if (this.running) return;
    this.running = true;
    this.startedAt = Date.now();
    this.attempt = 0;
    this.open();
    this.tickTimer = setInterval(() => this.tick(), 50);
  }

  /** Close the connection (logout). */
  stop(): void {
    this.running = false;
    if (this.reconnectTimer !== null) clearTimeout(this.reconnectTimer);
    if (this.tickTimer !== null) clearInterval(this.tickTimer);
    this.reconnectTimer = null;
    this.tickTimer = null;
    const ws = this.ws;
    this.ws = null;
    ws?.close(1000, "logged out");
    this.connected = false;
  }

  /** Listen to sample frames; `channels` (names) and `maxRows` shape the subscription. */
  onFrame(fn: FrameListener, opts: { channels?: string[] | null; maxRows?: number | null } = {}): () => void {
    const l: Listener = { fn, channels: opts.channels ?? null, maxRows: opts.maxRows ?? null };
    this.listeners.add(l);
    this.sendSubscription();
    return () => {
      this.listeners.delete(l);
      this.sendSubscription();
    };
  }

  /** Record the latency of a drawn frame whose newest sample is at `epochUnixS + tS`. */
  markDrawn(epochUnixS: number, tS: number): void {
    const lat = Date.now() / 1000 - (epochUnixS + tS);
    if (!Number.isFinite(lat)) return;
    if (this.latencies.length < LATENCY_KEEP) this.latencies.push(lat);
    else this.latencies[this.latencyNext] = lat;
    this.latencyNext = (this.latencyNext + 1) % LATENCY_KEEP;
  }

  /** The kept latencies (s), oldest first. */
  latencySamples(): number[] {
    if (this.latencies.length < LATENCY_KEEP) return [...this.latencies];
    return [...this.latencies.slice(this.latencyNext), ...this.latencies.slice(0, this.latencyNext)];
  }

  /** p50/p99/max of the kept latencies (s) and their count. */
  latency(): { n: number; p50_s: number | null; p99_s: number | null; max_s: number | null } {
    const s = [...this.latencies].sort((a, b) => a - b);
    return { n: s.length, p50_s: quantile(s, 0.5), p99_s: quantile(s, 0.99), max_s: s.length ? s[s.length - 1] : null };
  }

  /** The controller heartbeat's age now (s): the state's, aged by the time since it came. */
  heartbeatAgeS(): number | null {
    const st = this.state;
    if (st === null || st.controller_heartbeat_age_s === null) return null;
    return st.controller_heartbeat_age_s + Math.max(0, this.now - this.stateAt) / 1000;
  }

  /** The controller is attached but does not beat (state says so, or its heartbeat aged out). */
  controllerNotResponding(): boolean {
    const st = this.state;
    if (!this.connected || st === null || st.connected !== true) return false;
    if (st.alive === false) return true;
    const age = this.heartbeatAgeS();
    return age !== null && age > HEARTBEAT_STALE_S;
  }

  // ---- internals -----------------------------------------------------------------------------
  private url(): string {
    const scheme = window.location.protocol === "https:" ? "wss:" : "ws:";
    return `${scheme}//${window.location.host}/api/v1/stream`;
  }

  private open(): void {
    if (!this.running) return;
    let ws: WebSocket;
    try {
      ws = new WebSocket(this.url());
    } catch (e) {
      this.lastProblem = `cannot open the stream: ${String(e)}`;
      this.scheduleReconnect();
      return;
    }
    ws.binaryType = "arraybuffer";
    this.ws = ws;
    ws.onopen = () => {
      if (this.ws !== ws) return;
      this.lastMessageAt = Date.now();
      this.sendSubscription();
    };
    ws.onmessage = (ev: MessageEvent) => {
      if (this.ws !== ws) return;
      this.onMessage(ev.data);
    };
    ws.onclose = (ev: CloseEvent) => {
      if (this.ws !== ws) return;
      this.ws = null;
      this.connected = false;
      if (ev.code === 4401) {
        this.lastProblem = `the server ended the stream: ${ev.reason || "login expired"}`;
        void session.refresh(); // the login page, if the login is gone
      } else if (ev.code === 4403) {
        this.lastProblem = "the server refused the stream from this origin";
      } else {
        this.lastProblem = `the stream closed (code ${ev.code}${ev.reason ? `: ${ev.reason}` : ""})`;
      }
      this.scheduleReconnect();
    };
  }

  private scheduleReconnect(): void {
    if (!this.running || this.reconnectTimer !== null) return;
    const delay = BACKOFF_MS[Math.min(this.attempt, BACKOFF_MS.length - 1)];
    this.attempt += 1;
    this.reconnectTimer = setTimeout(() => {
      this.reconnectTimer = null;
      this.reconnects += 1;
      this.open();
    }, delay);
  }

  private onMessage(data: unknown): void {
    const t = Date.now();
    this.lastMessageAt = t;
    if (!this.connected) {
      this.connected = true;
      this.lastProblem = null;
    }
    if (data instanceof ArrayBuffer) {
      let frame: SampleFrame;
      try {
        frame = decodeFrame(data);
      } catch (e) {
        this.lastServerError = String(e);
        return;
      }
      this.frames += 1;
      this.framesThisSecond += 1;
      if (frame.n > 0) this.arrivalLagS = t / 1000 - (frame.epochUnixS + frame.t[frame.n - 1]);
      if (frame.droppedTotal !== this.droppedTotal) this.droppedTotal = frame.droppedTotal;
      const hello = this.hello;
      if (hello === null) return;
      for (const l of this.listeners) l.fn(frame, hello);
      return;
    }
    if (typeof data !== "string") return;
    let msg;
    try {
      msg = parseMessage(data);
    } catch (e) {
      this.lastServerError = String(e);
      return;
    }
    switch (msg.type) {
      case "hello":
        this.hello = msg;
        this.attempt = 0;
        this.sendSubscription();
        break;
      case "state":
        this.state = msg;
        this.stateAt = t;
        this.now = t;
        break;
      case "dropped":
        this.droppedTotal = msg.total;
        break;
      case "error":
        this.lastServerError = msg.detail;
        break;
      case "pong":
        break;
    }
  }

  /** The union of what the listeners want (all channels if one wants all). */
  private sendSubscription(): void {
    const ws = this.ws;
    if (ws === null || ws.readyState !== WebSocket.OPEN || this.hello === null) return;
    const known = new Set(this.hello.channels.map((c) => c.name));
    if (known.size === 0) return;
    let channels: string[] | null = [];
    // rows: the largest any listener asks for; no limit if one wants every sample
    let maxRows: number | null = 0;
    for (const l of this.listeners) {
      if (l.channels === null) channels = null;
      else if (channels !== null) for (const c of l.channels) if (known.has(c) && !channels.includes(c)) channels.push(c);
      maxRows = l.maxRows === null || maxRows === null ? null : Math.max(maxRows, l.maxRows);
    }
    let maxFps: number = FPS_LEVELS[this.fpsLevel];
    if (this.listeners.size === 0) {
      // nobody plots: one channel at 1 frame/s keeps the stream (and its state messages) cheap
      channels = [this.hello.channels[0].name];
      maxFps = 1;
      maxRows = 2;
    } else if (channels !== null && channels.length === 0) {
      return; // listeners want channels this controller does not publish
    }
    const sub: SubscribeMessage = { type: "subscribe", channels, max_fps: maxFps, max_rows: maxRows };
    ws.send(JSON.stringify(sub));
  }

  /** Step the asked frame rate down when frames arrive late, up when they are on time again. */
  private adapt(t: number): void {
    const lag = this.arrivalLagS;
    if (!this.connected || !Number.isFinite(lag) || this.listeners.size === 0) return;
    if (lag > LAG_HIGH_S) {
      this.lagOkSince = 0;
      // one step per second at most: the backlog needs time to drain after a step
      if (this.fpsLevel < FPS_LEVELS.length - 1 && t - this.levelChangedAt > 1000) {
        this.fpsLevel += 1;
        this.levelChangedAt = t;
        this.sendSubscription();
      }
    } else if (lag < LAG_OK_S) {
      if (this.lagOkSince === 0) this.lagOkSince = t;
      if (this.fpsLevel > 0 && t - this.lagOkSince > 3000 && t - this.levelChangedAt > 3000) {
        this.fpsLevel -= 1;
        this.levelChangedAt = t;
        this.sendSubscription();
      }
    } else this.lagOkSince = 0;
  }

  private tick(): void {
    const t = Date.now();
    this.now = t;
    if (t - this.fpsWindowStart >= 1000) {
      this.framesPerS = Math.round((this.framesThisSecond * 1000) / (t - this.fpsWindowStart));
      this.framesThisSecond = 0;
      this.fpsWindowStart = t;
    }
    this.adapt(t);
    if (this.ws !== null && this.lastMessageAt > 0 && t - this.lastMessageAt > WATCHDOG_MS) {
      if (this.connected) {
        this.connected = false;
        this.lastProblem = `no message from the console for ${((t - this.lastMessageAt) / 1000).toFixed(1)} s`;
      }
      // a stalled socket may never close by itself: drop it and connect again
      if (t - this.lastMessageAt > WATCHDOG_MS + 1000) {
        const ws = this.ws;
        this.ws = null;
        ws.onclose = null;
        ws.close();
        this.scheduleReconnect();
      }
    }
  }
}

export const telemetry = new Telemetry();

/** Read-only debug view for benchmarks and the browser's console. */
const debugView = Object.freeze({
  get connected(): boolean {
    return telemetry.connected;
  },
  get framesPerS(): number {
    return telemetry.framesPerS;
  },
  get frames(): number {
    return telemetry.frames;
  },
  get droppedTotal(): number {
    return telemetry.droppedTotal;
  },
  get lastMessageAt(): number {
    return telemetry.lastMessageAt;
  },
  get state(): StateMessage | null {
    return telemetry.state === null ? null : (JSON.parse(JSON.stringify(telemetry.state)) as StateMessage);
  },
  get askedFps(): number {
    return FPS_LEVELS[telemetry.fpsLevel];
  },
  get arrivalLagS(): number {
    return telemetry.arrivalLagS;
  },
  latency() {
    return telemetry.latency();
  },
  /** Every kept latency (s), oldest first (the telemetry benchmark). */
  latencies(): number[] {
    return telemetry.latencySamples();
  },
  /** Frames received, frames the server dropped for this page, reconnections (the soak). */
  counters(): { frames: number; dropped: number; reconnects: number } {
    return { frames: telemetry.frames, dropped: telemetry.droppedTotal, reconnects: telemetry.reconnects };
  },
});

declare global {
  interface Window {
    __limpactTelemetry?: typeof debugView;
  }
}

if (typeof window !== "undefined") {
  Object.defineProperty(window, "__limpactTelemetry", { value: debugView, writable: false, configurable: false });
}
