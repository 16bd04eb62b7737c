// The sample frame decoder against frames encoded by hand per the wire format (version 1).
import { describe, expect, it } from "vitest";
import { decodeFrame, encodeFrame, FrameError, frameBytes, indexBlockBytes, parseMessage } from "./stream";

/** A frame written byte by byte from the spec (not with encodeFrame). */
function handFrame(opts: { magic?: string; version?: number; flags?: number } = {}): ArrayBuffer {
  const n = 3;
  const c = 3; // 6 bytes of indices, padded to 8
  const buf = new ArrayBuffer(32 + 8 + 8 * n + 4 * n * c);
  const dv = new DataView(buf);
  const magic = opts.magic ?? "LMS1";
  for (let i = 0; i < 4; i++) dv.setUint8(i, magic.charCodeAt(i));
  dv.setUint16(4, opts.version ?? 1, true);
  dv.setUint16(6, opts.flags ?? 0, true);
  dv.setUint32(8, 42, true); // seq
  dv.setUint32(12, 7, true); // dropped total
  dv.setUint32(16, n, true);
  dv.setUint16(20, c, true);
  dv.setUint16(22, 0, true);
  dv.setFloat64(24, 1766355000.25, true);
  dv.setUint16(32, 5, true);
  dv.setUint16(34, 0, true);
  dv.setUint16(36, 65, true);
  // t at 40
  [0.001, 0.002, 0.003].forEach((t, i) => dv.setFloat64(40 + 8 * i, t, true));
  const vals = [
    [1.5, 2.5, 3.5],
    [-1, -2, -3],
    [100, 200, 300],
  ];
  vals.forEach((col, k) => col.forEach((v, i) => dv.setFloat32(64 + 4 * (k * n + i), v, true)));
  return buf;
}

describe("decodeFrame", () => {
  it("reads the header, the channel indices, t and the values channel-major", () => {
    const f = decodeFrame(handFrame());
    expect(f.version).toBe(1);
    expect(f.seq).toBe(42);
    expect(f.droppedTotal).toBe(7);
    expect(f.n).toBe(3);
    expect(f.epochUnixS).toBe(1766355000.25);
    expect([...f.channels]).toEqual([5, 0, 65]);
    expect([...f.t]).toEqual([0.001, 0.002, 0.003]);
    expect(f.values.map((v) => [...v])).toEqual([
      [1.5, 2.5, 3.5],
      [-1, -2, -3],
      [100, 200, 300],
    ]);
    expect(f.decimated).toBe(false);
  });

  it("is zero-copy on an aligned buffer", () => {
    const buf = handFrame();
    const f = decodeFrame(buf);
    expect(f.t.buffer).toBe(buf);
    expect(f.values[2].buffer).toBe(buf);
    expect(f.values[1].byteOffset).toBe(64 + 12);
  });

  it("copies when the frame sits at an unaligned offset", () => {
    const frame = new Uint8Array(handFrame());
    const big = new Uint8Array(frame.length + 3);
    big.set(frame, 3);
    const f = decodeFrame(big.buffer, 3, frame.length);
    expect(f.t.buffer).not.toBe(big.buffer);
    expect([...f.values[0]]).toEqual([1.5, 2.5, 3.5]);
  });

  it("reads the decimated flag", () => {
    expect(decodeFrame(handFrame({ flags: 1 })).decimated).toBe(true);
    expect(decodeFrame(handFrame({ flags: 2 })).decimated).toBe(false);
  });

  it("refuses a bad magic, naming it", () => {
    expect(() => decodeFrame(handFrame({ magic: "LMS2" }))).toThrow(FrameError);
    expect(() => decodeFrame(handFrame({ magic: "XXXX" }))).toThrow(/magic "XXXX", expected "LMS1"/);
  });

  it("refuses another version", () => {
    expect(() => decodeFrame(handFrame({ version: 2 }))).toThrow(/version 2/);
  });

  it("refuses a truncated frame and a short header", () => {
    const buf = handFrame();
    expect(() => decodeFrame(buf.slice(0, buf.byteLength - 4))).toThrow(/expected 100 for 3 rows of 3 channels/);
    expect(() => decodeFrame(buf.slice(0, 20))).toThrow(/shorter than its 32-byte header/);
    const longer = new Uint8Array(buf.byteLength + 8);
    longer.set(new Uint8Array(buf));
    expect(() => decodeFrame(longer.buffer)).toThrow(FrameError);
  });

  it("pads the index block to 8 bytes", () => {
    expect(indexBlockBytes(0)).toBe(0);
    expect(indexBlockBytes(1)).toBe(8);
    expect(indexBlockBytes(4)).toBe(8);
    expect(indexBlockBytes(5)).toBe(16);
    expect(frameBytes(3, 3)).toBe(100);
  });

  it("round-trips encodeFrame, including an empty frame", () => {
    const buf = encodeFrame({ seq: 1, epochUnixS: 10, channels: [1, 2, 3, 4, 5], t: [0.5, 0.6], values: [[1, 2], [3, 4], [5, 6], [7, 8], [9, 10]] });
    const f = decodeFrame(buf);
    expect([...f.channels]).toEqual([1, 2, 3, 4, 5]);
    expect([...f.values[4]]).toEqual([9, 10]);
    const e = decodeFrame(encodeFrame({ seq: 2, epochUnixS: 10, channels: [], t: [], values: [] }));
    expect(e.n).toBe(0);
    expect(e.values).toEqual([]);
  });
});

describe("parseMessage", () => {
  it("parses a known type and refuses others", () => {
    expect(parseMessage('{"type":"dropped","frames":2,"total":5}')).toEqual({ type: "dropped", frames: 2, total: 5 });
    expect(() => parseMessage('{"type":"nope"}')).toThrow(/"nope" is unknown/);
    expect(() => parseMessage("not json")).toThrow(/not JSON/);
    expect(() => parseMessage("[1]")).toThrow(/not a JSON object/);
  });
});
