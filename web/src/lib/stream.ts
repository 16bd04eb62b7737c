// The telemetry stream's wire format, version 1 (docs: /work/stream-spec.md, docs/console.md):
// the decoder of the binary sample frame and the JSON messages' types. Pure functions, no DOM.
//
// Binary frame (little-endian): a 32-byte header (magic "LMS1", u16 version, u16 flags, u32 seq,
// u32 dropped total, u32 n rows, u16 c channels, u16 reserved, f64 epoch_unix_s), u16[c] channel
// indices padded to a multiple of 8 bytes, f64[n] t_s, then f32[c][n] values channel-major.

export const MAGIC = "LMS1";
export const VERSION = 1;
export const HEADER_BYTES = 32;
/** Flag bit 0: rows come in (min, max) pairs per bucket. */
export const FLAG_DECIMATED = 1;

export interface SampleFrame {
  version: number;
  flags: number;
  /** Min/max decimated (flag bit 0). */
  decimated: boolean;
  /** Frame sequence number, 1, 2, ... per connection (a gap: frames were dropped). */
  seq: number;
  /** Frames dropped for this connection so far. */
  droppedTotal: number;
  /** Rows (samples) in this frame. */
  n: number;
  epochUnixS: number;
  /** Index into hello's channels of each value column. */
  channels: Uint16Array;
  /** Seconds since tick 0 per row. */
  t: Float64Array;
  /** One array of n values per channel (in the order of `channels`). */
  values: Float32Array[];
}

export class FrameError extends Error {
  constructor(message: string) {
    super(message);
    this.name = "FrameError";
  }
}

/** Bytes of the channel index block for c channels: 2c rounded up to a multiple of 8. */
export function indexBlockBytes(c: number): number {
  return Math.ceil((2 * c) / 8) * 8;
}

/** Total bytes of a frame with n rows and c channels. */
export function frameBytes(n: number, c: number): number {
  return HEADER_BYTES + indexBlockBytes(c) + 8 * n + 4 * n * c;
}

/**
 * Decode one binary sample frame. The typed arrays are views into `buf` where it is aligned
 * (always, for a buffer received from a WebSocket: offsets are multiples of 8), copies otherwise.
 * Throws a FrameError naming what is wrong (magic, version, length).
 */
export function decodeFrame(buf: ArrayBuffer, byteOffset = 0, byteLength?: number): SampleFrame {
  const len = byteLength ?? buf.byteLength - byteOffset;
  if (len < HEADER_BYTES) {
    throw new FrameError(`sample frame of ${len} bytes is shorter than its ${HEADER_BYTES}-byte header`);
  }
  const dv = new DataView(buf, byteOffset, len);
  const magic = String.fromCharCode(dv.getUint8(0), dv.getUint8(1), dv.getUint8(2), dv.getUint8(3));
  if (magic !== MAGIC) {
    throw new FrameError(`sample frame has magic ${JSON.stringify(magic)}, expected "${MAGIC}"`);
  }
  const version = dv.getUint16(4, true);
  if (version !== VERSION) {
    throw new FrameError(`sample frame has version ${version}; this console reads version ${VERSION}`);
  }
  const flags = dv.getUint16(6, true);
  const seq = dv.getUint32(8, true);
  const droppedTotal = dv.getUint32(12, true);
  const n = dv.getUint32(16, true);
  const c = dv.getUint16(20, true);
  const epochUnixS = dv.getFloat64(24, true);
  const expected = frameBytes(n, c);
  if (len !== expected) {
    throw new FrameError(
      `sample frame of ${len} bytes, expected ${expected} for ${n} rows of ${c} channels`,
    );
  }
  const base = byteOffset + HEADER_BYTES;
  const channels = view(Uint16Array, buf, base, c);
  const tOff = base + indexBlockBytes(c);
  const t = view(Float64Array, buf, tOff, n);
  const vOff = tOff + 8 * n;
  const values: Float32Array[] = [];
  for (let k = 0; k < c; k++) values.push(view(Float32Array, buf, vOff + 4 * n * k, n));
  return { version, flags, decimated: (flags & FLAG_DECIMATED) !== 0, seq, droppedTotal, n, epochUnixS, channels, t, values };
}

type TypedCtor<T> = {
  new (buffer: ArrayBuffer, byteOffset: number, length: number): T;
  new (length: number): T;
  BYTES_PER_ELEMENT: number;
};

function view<T extends Uint16Array | Float32Array | Float64Array>(
  Ctor: TypedCtor<T>,
  buf: ArrayBuffer,
  offset: number,
  length: number,
): T {
  if (offset % Ctor.BYTES_PER_ELEMENT === 0) return new Ctor(buf, offset, length);
  // unaligned (a frame inside a larger buffer at an odd offset): copy the bytes
  const bytes = new Uint8Array(buf, offset, length * Ctor.BYTES_PER_ELEMENT).slice();
  return new Ctor(bytes.buffer, 0, length);
}

/** Encode a frame (tests and the dev fake; the server has its own encoder). */
export function encodeFrame(f: {
  seq: number;
  droppedTotal?: number;
  flags?: number;
  epochUnixS: number;
  channels: number[];
  t: ArrayLike<number>;
  values: ArrayLike<number>[];
}): ArrayBuffer {
  const n = f.t.length;
  const c = f.channels.length;
  const buf = new ArrayBuffer(frameBytes(n, c));
  const dv = new DataView(buf);
  for (let i = 0; i < 4; i++) dv.setUint8(i, MAGIC.charCodeAt(i));
  dv.setUint16(4, VERSION, true);
  dv.setUint16(6, f.flags ?? 0, true);
  dv.setUint32(8, f.seq, true);
  dv.setUint32(12, f.droppedTotal ?? 0, true);
  dv.setUint32(16, n, true);
  dv.setUint16(20, c, true);
  dv.setUint16(22, 0, true);
  dv.setFloat64(24, f.epochUnixS, true);
  let o = HEADER_BYTES;
  for (let k = 0; k < c; k++) dv.setUint16(o + 2 * k, f.channels[k], true);
  o += indexBlockBytes(c);
  for (let i = 0; i < n; i++) dv.setFloat64(o + 8 * i, f.t[i], true);
  o += 8 * n;
  for (let k = 0; k < c; k++) {
    const col = f.values[k];
    if (col.length !== n) throw new FrameError(`channel ${k} has ${col.length} values, expected ${n}`);
    for (let i = 0; i < n; i++) dv.setFloat32(o + 4 * (k * n + i), col[i], true);
  }
  return buf;
}

// ---- JSON messages ---------------------------------------------------------------------------

export interface ChannelInfo {
  name: string;
  unit: string;
}

export interface HelloMessage {
  type: "hello";
  version: number;
  station: string;
  rate_hz: number;
  epoch_unix_s: number;
  channels: ChannelInfo[];
  max_fps: number;
}

export interface FaultInfo {
  name: string;
  /** A sentence: "elbow flexion torque 21.3 N m > 20 N m limit at 12.4 s, block 3". */
  text: string;
  value: number | null;
  threshold: number | null;
  unit: string | null;
  joint: string | null;
  t_s: number | null;
}

export interface TimingInfo {
  missed_10s: number;
  p99_lateness_us_10s: number | null;
  max_lateness_us_10s: number | null;
}

export interface LimitsInfo {
  q_min_deg: number[];
  q_max_deg: number[];
  tau_max_nm: number[];
}

export interface TrialInfo {
  id: string;
  progress_pct: number;
  block: number | null;
  time_left_s: number | null;
}

export interface StateMessage {
  type: "state";
  seq: number;
  server_time_unix_s: number;
  connected: boolean | null;
  alive: boolean | null;
  controller_heartbeat_age_s: number | null;
  server_heartbeat_age_s: number | null;
  state: string | null;
  mode: string | null;
  estop_active: boolean | null;
  latched_fault: boolean | null;
  faults: FaultInfo[] | null;
  timing: TimingInfo | null;
  supply_pressure_pa: number | null;
  limits: LimitsInfo | null;
  trial: TrialInfo | null;
  supervisor: { state: string; restarts: number } | null;
}

export interface DroppedMessage {
  type: "dropped";
  frames: number;
  total: number;
}

export interface ErrorMessage {
  type: "error";
  detail: string;
}

export interface PongMessage {
  type: "pong";
  t: number;
  server_time_unix_s: number;
}

export type ServerMessage = HelloMessage | StateMessage | DroppedMessage | ErrorMessage | PongMessage;

export interface SubscribeMessage {
  type: "subscribe";
  channels: string[] | null;
  max_fps: number;
  max_rows: number | null;
}

export interface PingMessage {
  type: "ping";
  t: number;
}

export type ClientMessage = SubscribeMessage | PingMessage;

const TYPES = new Set(["hello", "state", "dropped", "error", "pong"]);

/** Parse a text message; throws naming what is wrong (not JSON, no or unknown type). */
export function parseMessage(text: string): ServerMessage {
  let obj: unknown;
  try {
    obj = JSON.parse(text);
  } catch {
    throw new FrameError(`stream text message is not JSON: ${text.slice(0, 80)}`);
  }
  if (typeof obj !== "object" || obj === null || Array.isArray(obj)) {
    throw new FrameError("stream text message is not a JSON object");
  }
  const type = (obj as { type?: unknown }).type;
  if (typeof type !== "string" || !TYPES.has(type)) {
    throw new FrameError(
      `stream message type ${JSON.stringify(type)} is unknown; expected one of ${[...TYPES].join(", ")}`,
    );
  }
  return obj as ServerMessage;
}
