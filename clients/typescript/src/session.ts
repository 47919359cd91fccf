// StreamSession: a gRPC pose stream that survives server drains, crashes and restarts (the same
// design as the Python SDK's pepnet_client.session; docs/CLIENTS.md).
//
// Every window pulled from the caller goes into a bounded buffer and stays there until its answer
// arrives. When the stream fails (the server drains on SIGTERM, is killed, restarts, or refuses a
// window with a retryable error such as queue_full) the session reconnects with jittered
// exponential backoff, to the next target of its list, and resends the buffered windows first. The
// server answers a stream's windows in the order they were sent, so an answer always belongs to the
// oldest unanswered window: each window gets exactly one answer, in the caller's order. Events of a
// call that was given up on are ignored, so a late answer is never delivered twice.
import type * as grpc from "@grpc/grpc-js";
import { PoseError, grpcError, poseFromMessage, windowError, type Pose } from "./pose";
import { encodeWindow, type EncodedWindow } from "./encode";
import type { PoseFilter } from "./filter";
import type { Window } from "./windower";

export type Policy = "all" | "latest";
export type Answer = Pose | PoseError;

export interface Backoff {
  initialMs: number; // the first retry's delay
  maxMs: number;
  multiplier: number;
  jitter: number; // the delay is multiplied by a uniform factor in [1 - jitter, 1 + jitter]
}

export interface StreamOptions {
  fallbackTargets?: string[]; // tried in turn after the client's own target
  maxInFlight?: number; // unanswered windows at most (default 32); the caller is pulled only below it
  policy?: Policy; // "latest": pull the caller eagerly, keep maxUnsent windows, drop the oldest
  maxUnsent?: number; // policy "latest" (default 1)
  windowTimeoutMs?: number | null; // a window not answered this long after it was pulled is given up
  timeoutMs?: number | null; // the whole stream's deadline (default none)
  backoff?: Partial<Backoff>;
  maxFailures?: number | null; // consecutive failed connections before giving up (default none)
  filter?: PoseFilter; // smooths the poses yielded (refusals pass through)
}

export interface StreamStats {
  pulled: number; // windows taken from the caller
  sent: number; // window messages handed to gRPC, resends included
  resent: number;
  poses: number;
  refused: number; // windows the server refused (a PoseError with its rule)
  gaveUp: number; // windows not answered in time (a PoseError, reason "gave_up")
  dropped: number; // policy "latest": windows dropped unsent because the server fell behind
  reconnects: number;
  maxBuffered: number; // the most unanswered windows held at once
  targets: string[]; // the target of each connection, in order
}

/** What the session needs of the client: a fresh PoseService client for a target. */
export interface Connector {
  connect(target: string): grpc.Client & Record<string, Function>;
  metadata(): grpc.Metadata;
}

const RETRYABLE = new Set([14, 8, 4, 13, 2, 10, 1]); // UNAVAILABLE RESOURCE_EXHAUSTED DEADLINE INTERNAL UNKNOWN ABORTED CANCELLED
// The server's reasons (WindowError.reason, the pepnet-reason trailer) that no retry can fix.
const FINAL_REASONS = new Set([
  "invalid_argument", "malformed", "unsupported_media_type", "unauthenticated", "unknown_model", "too_large",
]); // prettier-ignore

/** Worth sending again: the server was busy, going away or gone; never a window that breaks a rule. */
export function retryable(err: PoseError): boolean {
  return err.grpcCode !== undefined && RETRYABLE.has(err.grpcCode) && !FINAL_REASONS.has(err.reason ?? "");
}

interface Entry {
  k: number;
  window: Window;
  message: { window: EncodedWindow };
  deadline: number;
  sends: number;
}

type Event = { g: number; answer?: any; end?: true; error?: grpc.ServiceError };

/**
 * Iterate it (`for await`) for one answer per window, a Pose or a PoseError, in the caller's order.
 * An exception thrown by the caller's iterator is thrown here unchanged, after the windows already
 * taken have been answered. Leaving the loop early (break, return, throw) cancels the call at once.
 */
export class StreamSession implements AsyncIterable<Answer> {
  readonly stats: StreamStats = {
    pulled: 0, sent: 0, resent: 0, poses: 0, refused: 0, gaveUp: 0, dropped: 0, reconnects: 0,
    maxBuffered: 0, targets: [],
  }; // prettier-ignore
  private readonly targets: string[];
  private readonly maxInFlight: number;
  private readonly policy: Policy;
  private readonly maxUnsent: number;
  private readonly windowTimeoutMs: number | null;
  private readonly deadline: number;
  private readonly backoff: Backoff;
  private readonly maxFailures: number | null;
  private readonly filter: PoseFilter | undefined;
  private readonly source: Iterator<Window> | AsyncIterator<Window>;
  private buffer: Entry[] = []; // pulled, unanswered; buffer[0].k === head
  private head = 0;
  private tail = 0;
  private unsent: Window[] = [];
  private sourceDone = false;
  private sourceError: { error: unknown } | undefined;
  private pulling = false;
  private gen = 0;
  private sent: number[] = []; // k of each window written on the current call, in order
  private events: Event[] = [];
  private wakeLoop: (() => void) | undefined;
  private waiters: (() => void)[] = [];
  private rpc: (grpc.Client & Record<string, Function>) | undefined;
  private call: grpc.ClientDuplexStream<any, any> | undefined;
  private targetIndex = 0;
  private closed = false;
  private started = false;

  constructor(
    private readonly connector: Connector,
    windows: Iterable<Window> | AsyncIterable<Window>,
    targets: string[],
    options: StreamOptions = {},
  ) {
    if (targets.length === 0) throw new RangeError("targets: give at least one gRPC target");
    this.maxInFlight = options.maxInFlight ?? 32;
    if (!Number.isInteger(this.maxInFlight) || this.maxInFlight < 1) {
      throw new RangeError(`maxInFlight: must be an integer >= 1, got ${options.maxInFlight}`);
    }
    this.policy = options.policy ?? "all";
    if (this.policy !== "all" && this.policy !== "latest") {
      throw new RangeError(`policy: must be "all" or "latest", got ${JSON.stringify(this.policy)}`);
    }
    this.maxUnsent = options.maxUnsent ?? 1;
    if (!Number.isInteger(this.maxUnsent) || this.maxUnsent < 1) {
      throw new RangeError(`maxUnsent: must be an integer >= 1, got ${options.maxUnsent}`);
    }
    this.targets = [...targets];
    this.windowTimeoutMs = options.windowTimeoutMs === undefined ? 10_000 : options.windowTimeoutMs;
    this.deadline = options.timeoutMs == null ? Infinity : Date.now() + options.timeoutMs;
    this.backoff = { initialMs: 50, maxMs: 2000, multiplier: 2, jitter: 0.2, ...options.backoff };
    this.maxFailures = options.maxFailures ?? null;
    this.filter = options.filter;
    const w: any = windows;
    this.source = typeof w[Symbol.asyncIterator] === "function" ? w[Symbol.asyncIterator]() : w[Symbol.iterator]();
  }

  /** Windows pulled and not yet answered. */
  get buffered(): number {
    return this.buffer.length;
  }

  [Symbol.asyncIterator](): AsyncGenerator<Answer> {
    if (this.started) throw new Error("a StreamSession can be iterated once");
    this.started = true;
    if (this.policy === "latest") void this.pump();
    return this.run();
  }

  /** Cancel the call and stop pulling windows (idempotent). */
  close(): void {
    if (this.closed) return;
    this.closed = true;
    this.dropCall();
    this.rpc?.close();
    this.rpc = undefined;
  }

  private async *run(): AsyncGenerator<Answer> {
    let failures = 0; // consecutive connections that ended without an answer
    let progress = false; // an answer arrived on the current connection
    let retryAt = 0; // no connection before this time (backoff)
    try {
      for (;;) {
        if (Date.now() >= this.deadline) {
          this.dropCall();
          yield* this.giveUp(true);
          throw new PoseError("stream: the stream's deadline passed; every unanswered window was given up", {
            reason: "deadline_exceeded",
            grpcCode: 4,
          });
        }
        yield* this.giveUp(false);
        if (this.finished()) {
          if (this.sourceError) throw this.sourceError.error;
          return;
        }
        if (!this.call && Date.now() >= retryAt) {
          this.connect();
          progress = false;
        }
        const ev = await this.nextEvent(this.waitMs(retryAt));
        if (!ev || ev.g !== this.gen) continue; // a timeout, a wake-up, or an event of a call given up on
        if (ev.end) {
          this.call = undefined;
          this.gen++; // grpc-js may end a call twice ('error', then 'end'): only the first counts
          if (!ev.error && this.finished()) continue;
          const failed = ev.error ? grpcError(ev.error) : undefined;
          if (failed && !retryable(failed)) throw failed;
          failures = progress ? 0 : failures + 1;
          if (this.maxFailures !== null && failures >= this.maxFailures) {
            this.dropCall();
            yield* this.giveUp(true);
            const how = failed ? `status ${failed.grpcCode}` : "an early end";
            throw new PoseError(
              `stream: ${failures} connections failed in a row, the last with ${how}; every unanswered window was given up`,
              { reason: "unavailable", grpcCode: failed?.grpcCode },
            );
          }
          retryAt = Date.now() + Math.max((failed?.retryAfterS ?? 0) * 1000, this.delay(Math.max(failures, 1)));
          this.nextTarget();
          continue;
        }
        const out = this.take(ev.answer);
        if (out === undefined) continue;
        if (out instanceof PoseError && retryable(out)) {
          // e.g. queue_full: this window and the ones behind it go again, after a pause
          this.dropCall();
          failures = progress ? 0 : failures + 1;
          retryAt = Date.now() + Math.max((out.retryAfterS ?? 0) * 1000, this.delay(Math.max(failures, 1)));
          continue;
        }
        progress = true;
        failures = 0;
        this.buffer.shift();
        this.head++;
        this.notify();
        if (out instanceof PoseError) {
          this.stats.refused++;
          yield out;
        } else {
          this.stats.poses++;
          yield this.filter ? this.filter.apply(out) : out;
        }
      }
    } finally {
      this.close();
    }
  }

  private finished(): boolean {
    return this.sourceDone && this.buffer.length === 0 && this.unsent.length === 0;
  }

  private delay(failures: number): number {
    const b = this.backoff;
    const base = Math.min(b.maxMs, b.initialMs * b.multiplier ** (failures - 1));
    return base * (1 - b.jitter + 2 * b.jitter * Math.random());
  }

  private waitMs(retryAt: number): number {
    const now = Date.now();
    const until = [now + 500, this.deadline];
    if (!this.call) until.push(retryAt);
    if (this.buffer.length) until.push(this.buffer[0].deadline);
    return Math.max(0, Math.min(...until) - now);
  }

  private nextEvent(ms: number): Promise<Event | undefined> {
    const ev = this.events.shift();
    if (ev || ms <= 0) return Promise.resolve(ev);
    return new Promise((resolve) => {
      const timer = setTimeout(() => {
        this.wakeLoop = undefined;
        resolve(undefined);
      }, ms);
      this.wakeLoop = () => {
        clearTimeout(timer);
        this.wakeLoop = undefined;
        resolve(this.events.shift());
      };
    });
  }

  private post(ev: Event): void {
    this.events.push(ev);
    this.wakeLoop?.();
  }

  /** The answer for the oldest window written on this call; undefined for one given up already. */
  private take(answer: any): Answer | undefined {
    const k = this.sent.shift();
    if (k === undefined || k < this.head) return undefined;
    const entry = this.buffer[0];
    if (answer.result === "pose") {
      if (answer.pose.seq !== entry.window.seq) {
        throw new PoseError(
          `stream: the server answered seq ${answer.pose.seq} where seq ${entry.window.seq} was due (answers must come in the order sent)`,
          { reason: "internal" },
        );
      }
      return poseFromMessage(answer.pose);
    }
    return windowError(answer.error);
  }

  private *giveUp(everything: boolean): Generator<PoseError> {
    const now = Date.now();
    while (this.buffer.length && (everything || this.buffer[0].deadline <= now)) {
      const entry = this.buffer.shift()!;
      this.head++;
      this.notify();
      this.stats.gaveUp++;
      const within = everything ? "" : ` within ${this.windowTimeoutMs} ms`;
      yield new PoseError(`window ${entry.window.seq}: not answered${within}; given up`, {
        reason: "gave_up",
        seq: entry.window.seq,
      });
    }
  }

  // --- connections ----------------------------------------------------------------------------

  private connect(): void {
    const target = this.targets[this.targetIndex];
    this.rpc ??= this.connector.connect(target);
    const g = ++this.gen;
    this.sent = [];
    this.notify();
    if (this.stats.targets.length) this.stats.reconnects++;
    this.stats.targets.push(target);
    const options = this.deadline === Infinity ? {} : { deadline: this.deadline };
    const call: grpc.ClientDuplexStream<any, any> = this.rpc.StreamPoses(this.connector.metadata(), options);
    this.call = call;
    call.on("data", (answer: any) => this.post({ g, answer }));
    call.on("error", (error: grpc.ServiceError) => this.post({ g, end: true, error }));
    call.on("end", () => this.post({ g, end: true }));
    const up = { now: false }; // the server's initial metadata arrived (it sends it first)
    call.once("metadata", () => {
      up.now = true;
      this.notify();
    });
    void this.write(g, call, up);
  }

  private dropCall(): void {
    this.gen++;
    this.notify();
    const call = this.call;
    this.call = undefined;
    call?.cancel();
  }

  /** After a failure: a fresh client for the next target (a dead server's channel keeps failing). */
  private nextTarget(): void {
    this.rpc?.close();
    this.rpc = undefined;
    this.targetIndex = (this.targetIndex + 1) % this.targets.length;
  }

  private notify(): void {
    const waiters = this.waiters;
    this.waiters = [];
    for (const w of waiters) w();
  }

  private changed(): Promise<void> {
    return new Promise((resolve) => this.waiters.push(resolve));
  }

  /** The windows of call g: the buffered ones again, then new ones while slots are free. */
  private async write(g: number, call: grpc.ClientDuplexStream<any, any>, up: { now: boolean }): Promise<void> {
    let cursor = this.head;
    let written = 0;
    while (this.gen === g && !this.closed) {
      // One window goes ahead of the server's metadata, the rest wait for it, as in the Python and C++
      // SDKs (whose gRPC write blocks until sent): grpc-js would queue every write to a call that
      // never comes up, counting them as sent and pulling the caller for windows it must give up.
      if (written > 0 && !up.now) {
        await this.changed();
        continue;
      }
      cursor = Math.max(cursor, this.head);
      if (cursor < this.tail) {
        const entry = this.buffer[cursor - this.head];
        this.sent.push(cursor);
        entry.sends++;
        this.stats.sent++;
        if (entry.sends > 1) this.stats.resent++;
        cursor++;
        written++;
        if (!call.write(entry.message)) {
          await Promise.race([new Promise((resolve) => call.once("drain", resolve)), this.changed()]);
        }
        continue;
      }
      if (this.tail - this.head >= this.maxInFlight) {
        await this.changed();
        continue;
      }
      const waiting = this.unsent.shift();
      if (waiting) {
        this.admit(waiting);
        continue;
      }
      if (this.sourceDone) {
        call.end(); // half-close: the server answers the rest and ends the call
        return;
      }
      if (this.policy === "latest" || this.pulling) {
        await this.changed();
        continue;
      }
      this.pulling = true;
      let r: IteratorResult<Window>;
      try {
        r = await this.source.next();
      } catch (error) {
        this.endSource({ error });
        continue;
      } finally {
        this.pulling = false;
      }
      if (r.done) this.endSource(undefined);
      else {
        this.stats.pulled++;
        this.admit(r.value);
      }
    }
  }

  private admit(window: Window): void {
    const deadline = this.windowTimeoutMs === null ? Infinity : Date.now() + this.windowTimeoutMs;
    this.buffer.push({ k: this.tail++, window, message: { window: encodeWindow(window) }, deadline, sends: 0 });
    this.stats.maxBuffered = Math.max(this.stats.maxBuffered, this.buffer.length);
    this.notify();
  }

  /** Policy "latest": pull the caller as fast as it yields; keep the newest maxUnsent windows. */
  private async pump(): Promise<void> {
    while (!this.closed) {
      let r: IteratorResult<Window>;
      try {
        r = await this.source.next();
      } catch (error) {
        this.endSource({ error });
        return;
      }
      if (r.done) {
        this.endSource(undefined);
        return;
      }
      this.stats.pulled++;
      if (this.unsent.length >= this.maxUnsent) {
        this.unsent.shift();
        this.stats.dropped++;
      }
      this.unsent.push(r.value);
      this.notify();
      await new Promise((resolve) => setImmediate(resolve)); // a synchronous source must not starve the loop
    }
  }

  private endSource(error: { error: unknown } | undefined): void {
    this.sourceDone = true;
    this.sourceError = error;
    this.notify();
    this.post({ g: -1 }); // wake the loop
  }
}
