// Cutting the device's event stream into windows: the rule of pepnet.events.cut_windows.
//
// Windows are consecutive and do not overlap; a window closes at the first
// event that makes it hold more than N events, so each holds N + 1 events (the
// server samples it to N and answers with the pose at its last event). Events
// arrive in chunks of any size; the incomplete tail (at most N events) waits
// for the next chunk. The shared vectors in clients/vectors hold this file to
// the reference rule.
//
// t is a JS number of integer microseconds (exact up to 2^53 us, about 285
// years), kept in a Float64Array: arithmetic and JSON stay plain numbers, and
// encodeWindow writes it as int64 little-endian.

/** A chunk of events, or a window: one element per event in every array. */
export interface Events {
  t: ArrayLike<number>; // integer microseconds, non-decreasing
  x: ArrayLike<number>; // pixel column, 0..65535 (the server checks the sensor width)
  y: ArrayLike<number>; // pixel row
  p?: ArrayLike<number>; // polarity 0/1, optional (the model does not use it)
}

export interface Window {
  t: Float64Array;
  x: Uint16Array;
  y: Uint16Array;
  p?: Uint8Array;
  seq: number; // the window's number in the stream, echoed in its pose
}

/** The last event's time: the pose the server answers is the pose at it. */
export function timestampUs(w: Window): number {
  return w.t[w.t.length - 1];
}

/** Streaming windows of n + 1 events: push chunks of any size, get the windows they complete. */
export class Windower {
  readonly n: number;
  readonly size: number;
  nextSeq: number;
  private tail: Window | undefined; // undefined until the first push fixes whether p is sent

  constructor(n: number, firstSeq = 0) {
    if (!Number.isInteger(n) || n <= 0) throw new RangeError(`n: must be a positive integer, got ${n}`);
    this.n = n;
    this.size = n + 1;
    this.nextSeq = firstSeq;
  }

  /** Events waiting in the incomplete tail (0..n). */
  get pending(): number {
    return this.tail ? this.tail.t.length : 0;
  }

  /** Append a chunk of events (in time order); return the windows it completes, oldest first. */
  push(chunk: Events): Window[] {
    const c = columns(chunk);
    const empty = { t: new Float64Array(0), x: new Uint16Array(0), y: new Uint16Array(0), seq: 0 };
    const tail = this.tail ?? { ...empty, p: c.p && new Uint8Array(0) };
    if ((c.p === undefined) !== (tail.p === undefined)) {
      const sent = tail.p ? "with" : "without";
      throw new RangeError(`p: this stream's first chunk came ${sent} polarities; every chunk must do the same`);
    }
    const all: Window = {
      t: concat(Float64Array, tail.t, c.t),
      x: concat(Uint16Array, tail.x, c.x),
      y: concat(Uint16Array, tail.y, c.y),
      p: c.p && tail.p ? concat(Uint8Array, tail.p, c.p) : undefined,
      seq: 0,
    };
    const count = Math.floor(all.t.length / this.size); // = cut_windows(len(t), n).length
    const windows: Window[] = [];
    for (let i = 0; i < count; i++) windows.push(slice(all, i * this.size, (i + 1) * this.size, this.nextSeq++));
    this.tail = slice(all, count * this.size, all.t.length, 0);
    return windows;
  }
}

/** A window from arrays of your own, checked like the windower's input. */
export function makeWindow(events: Events, seq = 0): Window {
  return { ...columns(events), seq };
}

/** floor(i * m / n), i = 0..n-1: the events kept when a window of m >= n events is sampled to n. */
export function sampleIndices(m: number, n: number): number[] {
  if (!(n > 0 && n <= m)) throw new RangeError(`n: must be in [1, ${m}] for a window of ${m} events, got ${n}`);
  // i * m stays far below 2^53 for any window the server takes, so this is exact integer arithmetic.
  return Array.from({ length: n }, (_, i) => Math.floor((i * m) / n));
}

/** The model's input for a window: float32 [n, 3] of (x px, y px, t us since the first event), row-major. */
export function relativePoints(w: Window, n: number): Float32Array {
  const idx = sampleIndices(w.t.length, n);
  const out = new Float32Array(n * 3);
  const t0 = w.t[idx[0]];
  idx.forEach((k, i) => {
    out[3 * i] = w.x[k];
    out[3 * i + 1] = w.y[k];
    out[3 * i + 2] = w.t[k] - t0;
  });
  return out;
}

type Ctor<A> = { new (n: number): A };

function concat<A extends Float64Array | Uint16Array | Uint8Array>(C: Ctor<A>, a: A, b: A): A {
  const out = new C(a.length + b.length);
  out.set(a);
  out.set(b, a.length);
  return out;
}

function slice(w: Window, a: number, b: number, seq: number): Window {
  return { t: w.t.slice(a, b), x: w.x.slice(a, b), y: w.y.slice(a, b), p: w.p?.slice(a, b), seq };
}

// The input rules of every SDK (docs/CLIENTS.md, clients/vectors/refusals.json): integer values in
// these ranges; t stops at 2^53 - 1 us (285 years), where JavaScript's numbers stop being exact.
function checked(name: string, values: ArrayLike<number>, min: number, max: number): void {
  for (let i = 0; i < values.length; i++) {
    const v = values[i];
    if (!Number.isInteger(v) || v < min || v > max) {
      throw new RangeError(`${name}: must hold integers in [${min}, ${max}], got ${v} at index ${i}`);
    }
  }
}

function columns(e: Events): Omit<Window, "seq"> {
  checked("t", e.t, Number.MIN_SAFE_INTEGER, Number.MAX_SAFE_INTEGER);
  checked("x", e.x, 0, 0xffff);
  checked("y", e.y, 0, 0xffff);
  if (e.p !== undefined) checked("p", e.p, 0, 0xff);
  const lengths: [string, number][] = [["t", e.t.length], ["x", e.x.length], ["y", e.y.length]];
  if (e.p) lengths.push(["p", e.p.length]);
  if (lengths.some(([, l]) => l !== e.t.length)) {
    const got = lengths.map(([k, l]) => `${k} ${l}`).join(", ");
    throw new RangeError(`events: t, x, y (and p) need the same length, got ${got}`);
  }
  return {
    t: Float64Array.from(e.t),
    x: Uint16Array.from(e.x),
    y: Uint16Array.from(e.y),
    p: e.p === undefined ? undefined : Uint8Array.from(e.p),
  };
}
