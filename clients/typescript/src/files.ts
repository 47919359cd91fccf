// Event files in, pose files out (the same rules as the Python SDK's pepnet_client.files).
//
// readEvents reads an IJRR / RPG events.txt (one event per line: `t x y p`, t in seconds as decimal
// text) in chunks, with t converted to integer microseconds exactly: the digits are read as written
// and rounded half up at the microsecond, as the server's reader does. `Math.round(t_s * 1e6)` is
// close but the float product is not the decimal number; clients/vectors/reader.json holds the cases.
// tumLine writes a pose as a TUM / IJRR groundtruth.txt line, `t tx ty tz qx qy qz qw`.
import { createReadStream } from "node:fs";
import { createInterface } from "node:readline";
import type { Pose } from "./pose";

/** A chunk of events as read: plain arrays, t in integer microseconds (an Events for Windower.push). */
export interface EventChunk {
  t: number[];
  x: number[];
  y: number[];
  p: number[];
}

/** Seconds as decimal text -> integer microseconds, rounded half up; a RangeError otherwise. */
export function micros(text: string): number {
  const m = /^(\d+)(?:\.(\d*))?$/.exec(text);
  if (!m) throw new RangeError(`not a number of seconds: ${JSON.stringify(text)}`);
  const digits = ((m[2] ?? "") + "0000000").slice(0, 7);
  const us = Number(m[1]) * 1_000_000 + Number(digits.slice(0, 6)) + (digits[6] >= "5" ? 1 : 0);
  if (!Number.isSafeInteger(us)) throw new RangeError(`seconds beyond 2^53 - 1 us: ${JSON.stringify(text)}`);
  return us;
}

/** Chunks of at most chunkEvents events ({t us, x, y, p}), in file order; blank lines skipped. */
export async function* readEvents(path: string, chunkEvents = 100_000): AsyncGenerator<EventChunk> {
  if (!Number.isInteger(chunkEvents) || chunkEvents < 1) {
    throw new RangeError(`chunkEvents: must be an integer >= 1, got ${chunkEvents}`);
  }
  let t: number[] = [];
  let x: number[] = [];
  let y: number[] = [];
  let p: number[] = [];
  let line = 0;
  for await (const text of createInterface({ input: createReadStream(path), crlfDelay: Infinity })) {
    line++;
    const fields = text.trim().split(/\s+/);
    if (fields.length === 1 && fields[0] === "") continue;
    if (fields.length !== 4) throw new RangeError(`${path}:${line}: expected 4 columns (t x y p), got ${fields.length}`);
    try {
      t.push(micros(fields[0]));
    } catch (err) {
      throw new RangeError(`${path}:${line}: ${(err as Error).message}`);
    }
    const [a, b, c] = fields.slice(1).map(Number);
    if (![a, b, c].every(Number.isInteger)) throw new RangeError(`${path}:${line}: x, y and p must be integers`);
    x.push(a);
    y.push(b);
    p.push(c);
    if (t.length === chunkEvents) {
      yield { t, x, y, p };
      t = [];
      x = [];
      y = [];
      p = [];
    }
  }
  if (t.length) yield { t, x, y, p };
}

/** `t tx ty tz qx qy qz qw`, t in seconds written exactly from the microseconds. */
export function tumLine(pose: Pose): string {
  const s = Math.floor(pose.timestampUs / 1_000_000);
  const us = String(pose.timestampUs - s * 1_000_000).padStart(6, "0");
  return [`${s}.${us}`, ...pose.translation, ...pose.quaternion].join(" ");
}
