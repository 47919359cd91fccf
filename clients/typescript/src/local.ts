// LocalPoseModel: the exported model in onnxruntime-node on the device, with the server's window
// rules and the same Pose type as PoseClient. onnxruntime-node is an optional peer dependency:
// `npm install onnxruntime-node --ignore-scripts` (its install script only fetches optional CUDA
// parts; the CPU binaries ship inside the package, so this works offline from a registry mirror).
// In a browser: load the file's bytes with `ort` set to onnxruntime-web (the viewer in server/static
// does); nothing here needs Node then.
import type { Pose } from "./pose";
import { relativePoints, timestampUs, type Window } from "./windower";

const OUTPUTS = ["translation", "quaternion", "euler"] as const;

export interface LocalOptions {
  threads?: number; // onnxruntime intra-op threads (default 1; 0: onnxruntime chooses)
  executionProviders?: string[]; // default ["cpu"]
  ort?: any; // an onnxruntime module of your own (e.g. onnxruntime-web); default require("onnxruntime-node")
}

/** The exported pepnet model (.onnx) on this machine; N and the sensor size come from its metadata. */
export class LocalPoseModel {
  private constructor(
    private readonly ort: any,
    private readonly session: any,
    readonly metadata: Record<string, unknown>,
    readonly numPoints: number,
    readonly sensorWidth: number,
    readonly sensorHeight: number,
  ) {}

  /** From a file path, or the file's bytes (a browser has no paths). */
  static async load(model: string | Uint8Array, options: LocalOptions = {}): Promise<LocalPoseModel> {
    let ort = options.ort;
    if (!ort) {
      try {
        ort = require("onnxruntime-node");
      } catch {
        throw new Error("LocalPoseModel needs onnxruntime-node: npm install onnxruntime-node --ignore-scripts");
      }
    }
    const path = typeof model === "string" ? model : "model";
    let bytes: Uint8Array;
    try {
      bytes = typeof model === "string" ? require("node:fs").readFileSync(model) : model;
    } catch {
      throw new RangeError(`path: no such model file ${path}`);
    }
    const metadata = pepnetMetadata(bytes);
    for (const key of ["num_points", "sensor_width", "sensor_height"]) {
      if (typeof metadata[key] !== "number") {
        throw new RangeError(`path: ${path} is not an exported pepnet model (no metadata ${key})`);
      }
    }
    const session = await ort.InferenceSession.create(bytes, {
      intraOpNumThreads: options.threads ?? 1,
      interOpNumThreads: 1,
      executionProviders: options.executionProviders ?? ["cpu"],
    });
    const n = (k: string) => metadata[k] as number;
    return new LocalPoseModel(ort, session, metadata, n("num_points"), n("sensor_width"), n("sensor_height"));
  }

  /** The server's rules for one window: a RangeError naming the field and the rule. */
  check(w: Window): void {
    const m = w.t.length;
    if (m < this.numPoints) throw new RangeError(`t: a window needs at least ${this.numPoints} events, got ${m}`);
    if (w.t[0] < 0) throw new RangeError(`t: timestamps must be >= 0 microseconds, got ${w.t[0]} at index 0`);
    for (let i = 1; i < m; i++) {
      if (w.t[i] < w.t[i - 1]) {
        throw new RangeError(
          `t: timestamps must not decrease (time order), t[${i}] = ${w.t[i]} < t[${i - 1}] = ${w.t[i - 1]}`,
        );
      }
    }
    for (const [name, bound, what] of [["x", this.sensorWidth, "width"], ["y", this.sensorHeight, "height"]] as const) {
      const a = w[name];
      const i = a.findIndex((v) => v >= bound);
      if (i >= 0) throw new RangeError(`${name}: must be in [0, ${bound}) (sensor ${what}), got ${a[i]} at index ${i}`);
    }
    const i = w.p ? w.p.findIndex((v) => v > 1) : -1;
    if (i >= 0) throw new RangeError(`p: polarity must be 0 or 1, got ${w.p![i]} at index ${i}`);
  }

  /** One pose per window, in order, each run at batch size 1 (equal to the server's B = 1 poses). */
  async predict(windows: Window | Window[]): Promise<Pose[]> {
    const batch = Array.isArray(windows) ? windows : [windows];
    batch.forEach((w) => this.check(w));
    const poses: Pose[] = [];
    for (const w of batch) {
      const events = new this.ort.Tensor("float32", relativePoints(w, this.numPoints), [1, this.numPoints, 3]);
      const start = performance.now(); // Node's and the browser's clock alike
      const out = await this.session.run({ events }, [...OUTPUTS]);
      const computeUs = Math.round((performance.now() - start) * 1000);
      const [t, q, e] = OUTPUTS.map((k) => Array.from(out[k].data as Float32Array));
      poses.push({
        seq: w.seq,
        timestampUs: timestampUs(w),
        translation: [t[0], t[1], t[2]],
        quaternion: [q[0], q[1], q[2], q[3]],
        euler: [e[0], e[1], e[2]],
        computeUs,
        queueUs: 0,
        batchSize: 1,
      });
    }
    return poses;
  }

  /** One pose per window as they come (the local counterpart of PoseClient.stream). */
  async *stream(windows: Iterable<Window> | AsyncIterable<Window>): AsyncGenerator<Pose> {
    for await (const w of windows) yield (await this.predict(w))[0];
  }
}

/** The `pepnet.*` entries of an ONNX file's metadata_props (ModelProto field 14), JSON-decoded. */
export function pepnetMetadata(bytes: Uint8Array): Record<string, unknown> {
  const out: Record<string, unknown> = {};
  const text = new TextDecoder();
  const fields = (buf: Uint8Array, visit: (field: number, value: Uint8Array) => void) => {
    let i = 0;
    const varint = (): number => {
      let v = 0;
      let scale = 1;
      for (;;) {
        const b = buf[i++];
        v += (b & 0x7f) * scale;
        if (b < 0x80) return v;
        scale *= 128;
      }
    };
    while (i < buf.length) {
      const key = varint();
      const wire = key % 8;
      const field = Math.floor(key / 8);
      if (wire === 0) varint();
      else if (wire === 1) i += 8;
      else if (wire === 5) i += 4;
      else if (wire === 2) {
        const len = varint();
        visit(field, buf.subarray(i, i + len));
        i += len;
      } else throw new RangeError(`model: not an ONNX file (wire type ${wire} at byte ${i})`);
    }
  };
  fields(bytes, (field, value) => {
    if (field !== 14) return;
    let k = "";
    let v = "";
    fields(value, (f, s) => {
      if (f === 1) k = text.decode(s);
      if (f === 2) v = text.decode(s);
    });
    if (k.startsWith("pepnet.")) out[k.slice("pepnet.".length)] = JSON.parse(v);
  });
  return out;
}
