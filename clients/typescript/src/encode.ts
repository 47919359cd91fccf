// A window in the wire's layout (proto/pepnet/v1/pose_service.proto): little-endian arrays,
// t int64, x and y uint16, p uint8 (empty when not sent).
import type { Window } from "./windower";

export interface EncodedWindow {
  num_events: number;
  t: Uint8Array;
  x: Uint8Array;
  y: Uint8Array;
  p: Uint8Array;
  seq: number;
}

export function encodeWindow(w: Window): EncodedWindow {
  const m = w.t.length;
  const p = w.p ? m : 0;
  // One allocation per window (t, x, y, p side by side), written through one DataView.
  const bytes = new Uint8Array(12 * m + p);
  const out = new DataView(bytes.buffer);
  const { t, x, y } = w;
  for (let i = 0; i < m; i++) {
    // int64 as two 32-bit halves: exact for |t| < 2^53, and no BigInt per event.
    const v = t[i];
    const hi = Math.floor(v / 0x1_0000_0000);
    out.setUint32(8 * i, v - hi * 0x1_0000_0000, true);
    out.setInt32(8 * i + 4, hi, true);
    out.setUint16(8 * m + 2 * i, x[i], true);
    out.setUint16(10 * m + 2 * i, y[i], true);
  }
  if (w.p) bytes.set(w.p, 12 * m);
  return {
    num_events: m,
    t: bytes.subarray(0, 8 * m),
    x: bytes.subarray(8 * m, 10 * m),
    y: bytes.subarray(10 * m, 12 * m),
    p: bytes.subarray(12 * m),
    seq: w.seq,
  };
}
