// The viewer page (docs/CLIENTS.md, "The viewer page"). Two feeds draw into one view:
// - the server's: /v1/viewer/simulate or /v1/viewer/stream answer server-sent events, read here from
//   fetch (EventSource cannot send the bearer token);
// - the page's own: the TypeScript SDK's Windower and LocalPoseModel on onnxruntime-web (WASM), on a
//   picked events.txt, with the served model file; no server call per window.
// window.pepnetViewer is what the browser test reads (tests/test_viewer.py).
import * as ort from "./vendor/onnxruntime-web/ort.wasm.bundle.min.mjs"; // finds its .wasm beside it
import * as sdk from "./vendor/pepnet-client.mjs";
import { TrajectoryView } from "./view3d.mjs";

ort.env.wasm.numThreads = 1; // more need a cross-origin-isolated page; one window is small

const $ = (id) => document.getElementById(id);
const view = new TrajectoryView($("view"));
const RATE_OVER = 30; // poses/s over the last this many arrivals
const fresh = (feed, state) => ({
  feed,
  state,
  poses: [], // as the model answered
  filtered: [], // through the pose filter
  filter: new sdk.PoseFilter(),
  truth: [],
  arrivals: [], // performance.now() of each pose
  error: null,
  abort: new AbortController(),
});
let run = fresh("-", "idle");
let model; // the LocalPoseModel, loaded on first use

window.pepnetViewer = {
  get state() { return run.state; },
  get error() { return run.error; },
  get poses() { return run.poses; },
  get filtered() { return run.filtered; },
  screenPoints: () => view.screenPoints(),
};

// The token: typed in, or given once as /#token=... (kept for this tab, then dropped from the URL).
const given = new URLSearchParams(location.hash.slice(1)).get("token");
if (given !== null) {
  sessionStorage.setItem("pepnet-token", given);
  history.replaceState(null, "", location.pathname);
}
$("token").value = sessionStorage.getItem("pepnet-token") ?? "";
$("token").addEventListener("change", () => {
  sessionStorage.setItem("pepnet-token", $("token").value);
  showModel();
});

function headers() {
  const token = $("token").value.trim();
  return token ? { Authorization: `Bearer ${token}` } : {};
}

/** fetch, with the token; a refusal becomes an Error with the server's message. */
async function fetchOk(url, init = {}) {
  const response = await fetch(url, { ...init, headers: { ...headers(), ...init.headers }, signal: run.abort.signal });
  if (!response.ok) {
    const body = await response.json().catch(() => ({}));
    throw new Error(`${response.status} ${url}: ${body.error ?? response.statusText}`);
  }
  return response;
}

function status(text, error = false) {
  $("status").textContent = text;
  $("status").classList.toggle("error", error);
}

async function showModel() {
  try {
    const info = await (await fetchOk("/v1/model")).json();
    $("model").textContent = `${info.name}, N = ${info.num_points}, sensor ${info.sensor_width} x ${info.sensor_height}`;
  } catch (err) {
    $("model").textContent = err.message.startsWith("401") ? "this server wants its token" : err.message;
  }
}

// The pose filter (the SDK's PoseFilter, one per feed, in stream order): the toggle picks which of
// the raw and the filtered poses the view and the numbers show.
$("filter").addEventListener("change", () => {
  draw();
  const last = drawn()[run.poses.length - 1];
  if (last) show(last);
});

function drawn() {
  return $("filter").checked ? run.filtered : run.poses;
}

function draw() {
  const poses = drawn();
  view.set({ pred: poses.map((p) => p.translation), truth: run.truth }, poses[poses.length - 1]);
}

function show(pose) {
  const fixed = (v) => v.map((a) => a.toFixed(6)).join("  ");
  $("feed").textContent = run.feed;
  $("seq").textContent = pose.seq;
  $("t").textContent = pose.timestampUs;
  $("translation").textContent = fixed(pose.translation);
  $("quaternion").textContent = fixed(pose.quaternion);
  $("euler").textContent = fixed(pose.euler);
  $("latency").textContent = pose.latencyMs.toFixed(2);
  $("count").textContent = run.poses.length;
  const recent = run.arrivals.slice(-RATE_OVER);
  const span = (recent[recent.length - 1] - recent[0]) / 1000;
  $("rate").textContent = span > 0 ? ((recent.length - 1) / span).toFixed(1) : "-";
}

function addPose(pose) {
  run.poses.push(pose);
  run.filtered.push(run.filter.apply(pose));
  run.arrivals.push(performance.now());
  show(drawn()[run.poses.length - 1]);
  draw();
}

/** Start a feed: the one before it stops, the view empties. */
async function start(feed, body) {
  run.abort.abort();
  const mine = fresh(feed, "running");
  run = mine;
  draw();
  status(`${feed}: starting`);
  try {
    await body();
    mine.state = "done";
  } catch (err) {
    mine.state = "error";
    mine.error = err.message;
  }
  if (run !== mine) return; // a newer feed has the page
  status(mine.error ? `${feed}: ${mine.error}` : `${feed}: ${mine.poses.length} poses`, Boolean(mine.error));
  draw();
}

/** The server's stream: its `info`, `truth`, `pose`, `error` and `end` events (server/viewer.py). */
async function streamFromServer(url, init) {
  const reader = (await fetchOk(url, init)).body.pipeThrough(new TextDecoderStream()).getReader();
  let buffer = "";
  for (;;) {
    const { value, done } = await reader.read();
    if (done) throw new Error("the server closed the stream before its end");
    buffer += value;
    let cut;
    while ((cut = buffer.indexOf("\n\n")) >= 0) {
      const lines = buffer.slice(0, cut).split("\n");
      buffer = buffer.slice(cut + 2);
      const event = lines.find((l) => l.startsWith("event: "))?.slice(7);
      const data = JSON.parse(lines.find((l) => l.startsWith("data: ")).slice(6));
      if (event === "info") status(`${run.feed}: ${data.windows} windows of ${data.events} events (${data.model})`);
      else if (event === "truth") run.truth = data.translation;
      else if (event === "pose") addPose(fromServer(data));
      else if (event === "error") throw new Error(data.error);
      else if (event === "end") return;
    }
  }
}

function fromServer(d) {
  return {
    seq: d.seq,
    timestampUs: d.timestamp_us,
    translation: d.translation,
    quaternion: d.quaternion,
    euler: d.euler,
    latencyMs: (d.queue_us + d.compute_us) / 1000, // the window's wait and its batch's model time
  };
}

/** The picked ground truth (TUM / IJRR groundtruth.txt: `t tx ty tz qx qy qz qw`), or none. */
async function pickedTruth() {
  const file = $("truth").files[0];
  if (!file) return [];
  const path = [];
  (await file.text()).split("\n").forEach((line, i) => {
    const fields = line.trim().split(/\s+/);
    if (fields[0] === "" || fields[0].startsWith("#")) return;
    const values = fields.map(Number);
    if (values.length !== 8 || !values.every(Number.isFinite)) {
      throw new RangeError(`${file.name}:${i + 1}: expected 8 numbers (t tx ty tz qx qy qz qw)`);
    }
    path.push(values.slice(1, 4));
  });
  return path;
}

function pickedEvents() {
  const file = $("events").files[0];
  if (!file) throw new Error("pick an events.txt first");
  return file;
}

/** The page's own feed: parse, cut with the SDK's Windower, run each window in onnxruntime-web. */
async function runHere() {
  const file = pickedEvents();
  run.truth = await pickedTruth();
  model ??= fetchOk("/v1/viewer/model.onnx")
    .then((r) => r.arrayBuffer())
    .then((bytes) => sdk.LocalPoseModel.load(new Uint8Array(bytes), { ort }))
    .catch((err) => {
      model = undefined; // try again next time
      throw err;
    });
  const local = await model;
  const events = sdk.parseEvents(await file.text(), file.name);
  const windows = new sdk.Windower(local.numPoints).push(events);
  status(`${run.feed}: ${windows.length} windows of ${events.t.length} events (onnxruntime-web)`);
  const { signal } = run.abort;
  for (const w of windows) {
    const begin = performance.now();
    const [pose] = await local.predict(w);
    if (signal.aborted) return;
    addPose({ ...pose, latencyMs: performance.now() - begin });
    await new Promise((resolve) => setTimeout(resolve)); // let the page draw between windows
  }
}

$("simulate").addEventListener("click", () => {
  const query = new URLSearchParams({ windows: $("windows").value });
  if ($("path").value) query.set("path", $("path").value);
  start("server, simulated", () => streamFromServer(`/v1/viewer/simulate?${query}`));
});
$("upload").addEventListener("click", () =>
  start("server, your events", async () => {
    const file = pickedEvents();
    run.truth = await pickedTruth();
    await streamFromServer("/v1/viewer/stream", { method: "POST", body: file });
  }),
);
$("local").addEventListener("click", () => start("this page (onnxruntime-web)", runHere));
showModel();
