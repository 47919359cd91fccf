// StreamSession and LocalPoseModel against a real server (PEPNET_TEST_SERVER, PEPNET_TEST_GRPC; set
// by tests/test_client_typescript.py, which also passes PEPNET_TEST_MODEL, the served model file):
// backpressure, the "latest" policy, given-up windows, deadlines, the caller's exceptions, leaving
// early, and local poses equal to the server's B = 1 poses within 1e-6. The SIGTERM/SIGKILL test
// is tests/test_client_resume.py (it drives test/resume-driver.ts).
import { test } from "node:test";
import * as assert from "node:assert/strict";
import { readFileSync } from "node:fs";
import * as path from "node:path";
import { LocalPoseModel, PoseClient, PoseError, PoseFilter, Windower, type Pose, type Window } from "../src";
import { VECTORS, pushInChunks } from "./support";

const url = process.env.PEPNET_TEST_SERVER;
const grpcTarget = process.env.PEPNET_TEST_GRPC;
const model = process.env.PEPNET_TEST_MODEL;
const skip = url && grpcTarget && model ? false : "PEPNET_TEST_SERVER, PEPNET_TEST_GRPC, PEPNET_TEST_MODEL not set";

function realWindows(): Window[] {
  const file = path.join(VECTORS, "windows.json");
  const c = JSON.parse(readFileSync(file, "utf8")).cases.find((c: any) => c.name === "ijrr-1024");
  return pushInChunks(new Windower(c.n), c.events, 1000);
}

const renumbered = (w: Window, seq: number): Window => ({ ...w, seq });
const sleep = (ms: number) => new Promise((resolve) => setTimeout(resolve, ms));

async function openStreams(): Promise<number> {
  const text = await (await fetch(`${url}/metrics`)).text();
  const line = text.split("\n").find((l) => l.startsWith("pepnet_open_streams "));
  return Number(line?.split(" ")[1] ?? 0);
}

test("StreamSession against a real server", { skip }, async (t) => {
  const windows = realWindows();
  const client = new PoseClient({ url, grpcTarget });
  t.after(() => client.close());

  await t.test("backpressure: the caller is pulled lazily, at most maxInFlight unanswered", async () => {
    let pulled = 0;
    function* source() {
      for (let i = 0; i < 30; i++) {
        pulled++;
        yield renumbered(windows[i % windows.length], i);
      }
    }
    const session = client.stream(source(), { maxInFlight: 3 });
    let got = 0;
    for await (const a of session) {
      assert.ok(!(a instanceof PoseError), String(a));
      assert.equal(a.seq, got);
      got++;
      assert.ok(pulled - got <= 3, `${pulled} pulled, ${got} answered`);
      if (got === 10) {
        await sleep(300); // a slow consumer: nothing more is pulled meanwhile
        assert.ok(pulled - got <= 3);
      }
    }
    assert.equal(got, 30);
    assert.ok(session.stats.maxBuffered <= 3);
  });

  await t.test("latest: stale windows are dropped and counted, the newest is answered", async () => {
    const total = 300;
    async function* camera() {
      for (let i = 0; i < total; i++) {
        yield renumbered(windows[i % windows.length], i);
        await new Promise((resolve) => setImmediate(resolve));
      }
    }
    const session = client.stream(camera(), { policy: "latest", maxInFlight: 2, maxUnsent: 1 });
    const seqs: number[] = [];
    for await (const a of session) if (!(a instanceof PoseError)) seqs.push(a.seq);
    assert.ok(session.stats.dropped > 0);
    assert.equal(seqs.length + session.stats.dropped, total);
    assert.equal(session.stats.pulled, total); // every window taken from the caller, dropped ones too
    assert.deepEqual(seqs, [...new Set(seqs)].sort((a, b) => a - b));
    assert.equal(seqs[seqs.length - 1], total - 1);
  });

  await t.test("windows not answered in time are reported by seq", async () => {
    const gone = new PoseClient({ grpcTarget: "127.0.0.1:9" });
    const started = Date.now();
    const answers: (Pose | PoseError)[] = [];
    for await (const a of gone.stream(windows, { windowTimeoutMs: 500, backoff: { maxMs: 100 } })) answers.push(a);
    assert.ok(Date.now() - started < 10_000);
    assert.deepEqual(answers.map((a) => [a instanceof PoseError && a.reason, a.seq]), windows.map((w) => ["gave_up", w.seq]));
    const outage = gone.stream(windows, { windowTimeoutMs: 300, backoff: { maxMs: 50 } });
    for await (const _ of outage);
    // at most one window is written ahead of a connection that never comes up, and pulled for it
    const { pulled, sent, gaveUp, targets } = outage.stats;
    assert.ok(sent <= targets.length && gaveUp === pulled && pulled === windows.length, JSON.stringify(outage.stats));
    assert.ok(targets.length >= windows.length, JSON.stringify(outage.stats));
    const session = gone.stream(windows, { windowTimeoutMs: null, timeoutMs: 800 });
    const given: (Pose | PoseError)[] = [];
    await assert.rejects(
      (async () => {
        for await (const a of session) given.push(a);
      })(),
      { name: "PoseError", reason: "deadline_exceeded" },
    );
    assert.ok(given.every((a) => a instanceof PoseError && a.reason === "gave_up"));
    await assert.rejects(
      (async () => {
        for await (const _ of gone.stream(windows, { windowTimeoutMs: null, maxFailures: 3 }));
      })(),
      { name: "PoseError", reason: "unavailable", message: /3 connections failed in a row/ },
    );
    gone.close();
  });

  await t.test("filter: the poses are smoothed as PoseFilter smooths them", async () => {
    const raw: Pose[] = [];
    for await (const a of client.stream(windows)) raw.push(a as Pose);
    const smoothed: Pose[] = [];
    for await (const a of client.stream(windows, { filter: new PoseFilter() })) smoothed.push(a as Pose);
    const f = new PoseFilter();
    const rows = (poses: Pose[]) => poses.map((p) => [...p.translation, ...p.quaternion, ...p.euler]);
    const want = rows(raw.map((p) => f.apply(p)));
    // within the model's own spread between batches of different sizes
    rows(smoothed).forEach((r, i) => r.forEach((v, j) => assert.ok(Math.abs(v - want[i][j]) < 1e-5, `pose ${i}[${j}]`)));
    assert.ok(rows(smoothed).some((r, i) => Math.abs(r[0] - rows(raw)[i][0]) > 1e-4)); // the filter moved them
  });

  await t.test("the caller's exception comes through unchanged, after the answers", async () => {
    class CameraUnplugged extends Error {}
    const error = new CameraUnplugged("usb: device 3 went away");
    async function* source() {
      yield* windows;
      throw error;
    }
    const seqs: number[] = [];
    await assert.rejects(
      (async () => {
        for await (const a of client.stream(source())) seqs.push(a.seq!);
      })(),
      (err) => err === error,
    );
    assert.deepEqual(seqs, windows.map((w) => w.seq));
  });

  await t.test("breaking out of a stream cancels it at once", async () => {
    let stop = false;
    function* endless() {
      for (let i = 0; !stop; i++) yield renumbered(windows[i % windows.length], i);
    }
    let n = 0;
    for await (const _ of client.stream(endless())) if (++n === 3) break;
    const deadline = Date.now() + 5000;
    while ((await openStreams()) > 0 && Date.now() < deadline) await sleep(20);
    stop = true;
    assert.equal(await openStreams(), 0);
  });

  await t.test("LocalPoseModel gives the server's B = 1 poses within 1e-6", async () => {
    const local = await LocalPoseModel.load(model!);
    assert.deepEqual([local.numPoints, local.sensorWidth, local.sensorHeight], [1024, 240, 180]);
    const mine = await local.predict(windows);
    const theirs: Pose[] = [];
    for (const w of windows) theirs.push(...(await client.predict(w)));
    assert.ok(theirs.every((p) => p.batchSize === 1));
    mine.forEach((p, i) => {
      const a = [...p.translation, ...p.quaternion, ...p.euler];
      const b = [...theirs[i].translation, ...theirs[i].quaternion, ...theirs[i].euler];
      assert.equal(p.seq, theirs[i].seq);
      assert.equal(p.timestampUs, theirs[i].timestampUs);
      a.forEach((v, j) => assert.ok(Math.abs(v - b[j]) <= 1e-6, `pose ${i}[${j}]: ${v} vs ${b[j]}`));
    });
    const bad = { ...windows[0], x: new Uint16Array(windows[0].t.length).fill(300) };
    await assert.rejects(local.predict(bad), { message: "x: must be in [0, 240) (sensor width), got 300 at index 0" });
  });
});
