// Helpers of the tests: the shared vectors and pushing a stream in chunks.
import * as path from "node:path";
import type { Window, Windower } from "../src";

export const VECTORS = path.join(__dirname, "..", "..", "..", "vectors");

export interface Case {
  name: string;
  n: number;
  first_seq: number;
  chunks: (number | "all")[];
  schedules: number[][]; // explicit chunk sizes (0: an empty chunk)
  events: { t: number[]; x: number[]; y: number[]; p?: number[] }; // no p: pushed without polarities
  windows: {
    seq: number;
    start: number;
    stop: number;
    timestamp_us: number;
    relative_points: number[][];
    encoded_hex: Record<"t" | "x" | "y" | "p", string>;
  }[];
  tail: number;
}

/** Push the stream in chunks of one size ("all": one push), or of the sizes listed (0: empty). */
export function pushInChunks(windower: Windower, events: Case["events"], chunk: number | "all" | number[]): Window[] {
  const total = events.t.length;
  let sizes: number[];
  if (Array.isArray(chunk)) sizes = chunk;
  else {
    const size = chunk === "all" ? Math.max(total, 1) : chunk;
    sizes = [];
    for (let a = 0; a < total || (a === 0 && total === 0); a += size) sizes.push(Math.min(size, total - a));
  }
  const out: Window[] = [];
  let a = 0;
  for (const size of sizes) {
    const part = (k: "t" | "x" | "y") => events[k].slice(a, a + size);
    const p = events.p?.slice(a, a + size);
    out.push(...windower.push({ t: part("t"), x: part("x"), y: part("y"), ...(p ? { p } : {}) }));
    a += size;
  }
  return out;
}

