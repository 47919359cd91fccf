// Runs an ONNX file in onnxruntime-web (wasm, 1 thread) in Node, for tests/test_export_runtimes.py and
// bench/bench_onnx.py: node run_web.mjs MODEL INPUT.bin BATCH N OUT_DIR [REPEATS]
// INPUT.bin holds float32 events [BATCH, N, 3]; OUT_DIR gets one .bin per output and result.json
// (output names, dims, types, session creation and median run seconds, wall clock and Node's CPU time).
import { readFileSync, writeFileSync } from "node:fs";
import { join } from "node:path";
import * as ort from "onnxruntime-web";

const [model, input, batch, n, outDir, repeats = "0"] = process.argv.slice(2);
ort.env.wasm.numThreads = 1;
const bytes = readFileSync(model);
const cpuS = (since) => {
  const used = process.cpuUsage(since);
  return (used.user + used.system) / 1e6;
};
let start = performance.now();
let cpu = process.cpuUsage();
const session = await ort.InferenceSession.create(bytes, { executionProviders: ["wasm"] });
const loadS = (performance.now() - start) / 1e3;
const loadCpuS = cpuS(cpu);
const raw = readFileSync(input);
const data = new Float32Array(raw.buffer, raw.byteOffset, raw.byteLength / 4);
const feeds = { events: new ort.Tensor("float32", data, [Number(batch), Number(n), 3]) };
const outputs = await session.run(feeds);
const times = [];
const cpuTimes = [];
for (let i = 0; i < Number(repeats); i++) {
  start = performance.now();
  cpu = process.cpuUsage();
  await session.run(feeds);
  times.push((performance.now() - start) / 1e3);
  cpuTimes.push(cpuS(cpu));
}
const median = (xs) => (xs.length ? xs.sort((a, b) => a - b)[Math.floor(xs.length / 2)] : null);
const result = {
  load_s: loadS,
  load_cpu_s: loadCpuS,
  run_s: median(times),
  run_cpu_s: median(cpuTimes),
  outputs: [],
};
for (const name of session.outputNames) {
  const t = outputs[name];
  writeFileSync(join(outDir, `${name}.bin`), Buffer.from(t.data.buffer, t.data.byteOffset, t.data.byteLength));
  result.outputs.push({ name, dims: t.dims, type: t.type });
}
writeFileSync(join(outDir, "result.json"), JSON.stringify(result));
