// Driven by tests/test_client_resume.py (not a node test): streams PEPNET_RESUME_COUNT windows (the
// windows of PEPNET_RESUME_WINDOWS, a JSON list of {t, x, y, p}, over and over; seq i is window
// i % length) to PEPNET_RESUME_TARGETS (comma-separated, tried in turn) through a resumable
// session, and prints one JSON line per answer and one with the session's stats at the end. The
// test kills and restarts servers while it reads the lines.
import { readFileSync } from "node:fs";
import { PoseClient, PoseError, makeWindow, type Window } from "../src";

async function main(): Promise<void> {
  const [first, ...fallbackTargets] = process.env.PEPNET_RESUME_TARGETS!.split(",");
  const events: { t: number[]; x: number[]; y: number[]; p: number[] }[] = JSON.parse(
    readFileSync(process.env.PEPNET_RESUME_WINDOWS!, "utf8"),
  );
  const count = Number(process.env.PEPNET_RESUME_COUNT);
  const pulled: number[] = [];
  function* source(): Generator<Window> {
    for (let i = 0; i < count; i++) {
      pulled.push(i);
      yield makeWindow(events[i % events.length], i);
    }
  }
  const client = new PoseClient({ grpcTarget: first });
  const session = client.stream(source(), {
    fallbackTargets,
    windowTimeoutMs: 120_000,
    maxInFlight: 32,
    backoff: { initialMs: 50, maxMs: 500 },
  });
  for await (const a of session) {
    const line =
      a instanceof PoseError
        ? { seq: a.seq, error: a.message, reason: a.reason }
        : { seq: a.seq, t: a.timestampUs, pose: [...a.translation, ...a.quaternion, ...a.euler] };
    process.stdout.write(JSON.stringify(line) + "\n");
  }
  process.stdout.write(JSON.stringify({ stats: session.stats, pulled }) + "\n");
  client.close();
}

main().catch((err) => {
  console.error(err);
  process.exit(1);
});
