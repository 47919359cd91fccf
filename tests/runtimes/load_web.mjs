// Session creation in onnxruntime-web (wasm, 1 thread) in Node, for bench/bench_onnx.py:
// node load_web.mjs MODEL... creates a session for each model in turn in this one process and prints, as
// JSON, each creation's wall clock and Node's CPU time in s. The first pays the runtime's start (its wasm
// module, its registries), so a trivial model first leaves the next one only its own file's share.
import { readFileSync } from "node:fs";
import * as ort from "onnxruntime-web";

ort.env.wasm.numThreads = 1;
const out = [];
for (const model of process.argv.slice(2)) {
  const bytes = readFileSync(model);
  const start = performance.now();
  const cpu = process.cpuUsage();
  const session = await ort.InferenceSession.create(bytes, { executionProviders: ["wasm"] });
  const used = process.cpuUsage(cpu);
  out.push({ model, wall_s: (performance.now() - start) / 1e3, cpu_s: (used.user + used.system) / 1e6 });
  await session.release();
}
console.log(JSON.stringify(out));
