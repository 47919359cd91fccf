// Event files in, pose files out (the same rules as the Python SDK's pepnet_client.files).
//
// readEvents reads an IJRR / RPG events.txt (one event per line: `t x y p`, t in seconds as decimal
// text, converted to integer microseconds exactly by eventtext.ts) in chunks.
// tumLine writes a pose as a TUM / IJRR groundtruth.txt line, `t tx ty tz qx qy qz qw`.
import { createReadStream } from "node:fs";
import { createInterface } from "node:readline";
import { type EventChunk, pushEventLine } from "./eventtext";
import type { Pose } from "./pose";

export { micros } from "./eventtext";
export type { EventChunk } from "./eventtext";

/** Chunks of at most chunkEvents events ({t us, x, y, p}), in file order; blank lines skipped. */
export async function* readEvents(path: string, chunkEvents = 100_000): AsyncGenerator<EventChunk> {
  if (!Number.isInteger(chunkEvents) || chunkEvents < 1) {
    throw new RangeError(`chunkEvents: must be an integer >= 1, got ${chunkEvents}`);
  }
  let chunk: EventChunk = { t: [], x: [], y: [], p: [] };
  let line = 0;
  for await (const text of createInterface({ input: createReadStream(path), crlfDelay: Infinity })) {
    line++;
    if (pushEventLine(chunk, text, `${path}:${line}`) && chunk.t.length === chunkEvents) {
      yield chunk;
      chunk = { t: [], x: [], y: [], p: [] };
    }
  }
  if (chunk.t.length) yield chunk;
}

/** `t tx ty tz qx qy qz qw`, t in seconds written exactly from the microseconds. */
export function tumLine(pose: Pose): string {
  const s = Math.floor(pose.timestampUs / 1_000_000);
  const us = String(pose.timestampUs - s * 1_000_000).padStart(6, "0");
  return [`${s}.${us}`, ...pose.translation, ...pose.quaternion].join(" ");
}
