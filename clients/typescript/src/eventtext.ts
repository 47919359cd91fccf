// The `t x y p` lines of an IJRR / RPG events.txt, without Node: files.ts reads files with these, and
// the browser viewer (server/static) parses a picked file with parseEvents.
//
// t is seconds as decimal text, converted to integer microseconds exactly: the digits are read as
// written and rounded half up at the microsecond, as the server's reader does. `Math.round(t_s * 1e6)`
// is close but the float product is not the decimal number; clients/vectors/reader.json holds the cases.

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

/** Append one line's event to `into`; false for a blank line. `where` ("file:line") prefixes errors. */
export function pushEventLine(into: EventChunk, text: string, where: string): boolean {
  const fields = text.trim().split(/\s+/);
  if (fields.length === 1 && fields[0] === "") return false;
  if (fields.length !== 4) throw new RangeError(`${where}: expected 4 columns (t x y p), got ${fields.length}`);
  let t: number;
  try {
    t = micros(fields[0]);
  } catch (err) {
    throw new RangeError(`${where}: ${(err as Error).message}`);
  }
  const [a, b, c] = fields.slice(1).map(Number);
  if (![a, b, c].every(Number.isInteger)) throw new RangeError(`${where}: x, y and p must be integers`);
  into.t.push(t);
  into.x.push(a);
  into.y.push(b);
  into.p.push(c);
  return true;
}

/** All events of an events.txt's text, in file order; blank lines skipped. */
export function parseEvents(text: string, source = "events.txt"): EventChunk {
  const out: EventChunk = { t: [], x: [], y: [], p: [] };
  text.split("\n").forEach((line, i) => pushEventLine(out, line, `${source}:${i + 1}`));
  return out;
}
