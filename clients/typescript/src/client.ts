// PoseClient: windows to the pepnet server's REST door (JSON or protobuf bodies, Node's fetch; the
// Open Inference Protocol route) or gRPC door (@grpc/grpc-js, with the wire's .proto loaded at run
// time); resumable streams are in ./session.
import * as path from "node:path";
import * as grpc from "@grpc/grpc-js";
import * as protoLoader from "@grpc/proto-loader";
import { encodeWindow } from "./encode";
import { PoseError, grpcError, poseFromJson, poseFromMessage, retryAfter, type Pose } from "./pose";
import { StreamSession, type StreamOptions } from "./session";
import { relativePoints, timestampUs, type Window } from "./windower";

export interface PoseClientOptions {
  url?: string; // REST, e.g. "http://127.0.0.1:8000"
  grpcTarget?: string; // gRPC, e.g. "127.0.0.1:50051"
  token?: string; // the server's bearer token, if it requires one
  timeoutMs?: number; // deadline of each call (default 10 s)
  grpcCredentials?: grpc.ChannelCredentials; // for a TLS server: grpc.credentials.createSsl()
  protoPath?: string; // default: the pose_service.proto the build copied into dist/proto
  retries?: number; // tries again after 429 / RESOURCE_EXHAUSTED or 503 / UNAVAILABLE (default 2)
  waitForReady?: boolean; // gRPC calls wait for the channel to connect (within their deadline)
  fetch?: typeof fetch; // REST: e.g. undici's fetch with a dispatcher that trusts a custom CA
}

export type Transport = "grpc" | "json" | "protobuf";

/** The served model and the server's limits (the wire's ModelInfo; the same over gRPC and REST). */
export interface ModelInfo {
  name: string; // the name to use in PredictRequest.model and /v2/models/{name}
  variant: string; // pepnet or pepnet-tiny
  sensor_width: number; // pixels; x must be below it
  sensor_height: number;
  num_points: number; // N: events per window after sampling
  version: string; // the package version that exported the model
  sha256: string; // of the model file
  min_events: number; // the fewest events a window may hold (>= N)
  max_events: number;
  max_windows: number; // the most windows one Predict may carry
  max_batch: number;
  max_message_bytes: number;
  git_commit: string;
  training_data_json: string;
  /** The one scene (sequence) a scene-specific model was trained on; "" if several. */
  scene: string;
}

/** A pose from the Open Inference Protocol route (no server timings there). */
export interface InferredPose {
  seq: number;
  timestampUs: number;
  translation: [number, number, number];
  quaternion: [number, number, number, number];
  euler: [number, number, number];
}

// Refusals worth another try (the server's reasons it answers with Retry-After, server/core.py RETRY),
// and gRPC's own names for a server that is busy or unreachable.
const BUSY = new Set([
  "queue_full", "over_budget", "too_many_connections", "too_many_streams", "not_ready", "resource_exhausted", "unavailable",
]); // prettier-ignore

const PROTO = path.join(__dirname, "..", "proto", "pepnet", "v1", "pose_service.proto");

/** A client of one pepnet server, over REST, gRPC, or both. */
export class PoseClient {
  readonly timeoutMs: number;
  readonly retries: number;
  private readonly url?: string;
  private readonly token?: string;
  private readonly grpcTarget?: string;
  private readonly credentials: grpc.ChannelCredentials;
  private readonly waitForReady: boolean;
  private readonly fetch: typeof fetch;
  private readonly service: any; // the PoseService client constructor, with its serializers
  private readonly rpc?: grpc.Client & Record<string, Function>;

  constructor(options: PoseClientOptions) {
    if (!options.url && !options.grpcTarget) {
      throw new RangeError("url, grpcTarget: give the server's REST URL, its gRPC target, or both");
    }
    this.url = options.url?.replace(/\/+$/, "");
    this.token = options.token;
    this.timeoutMs = options.timeoutMs ?? 10_000;
    this.retries = options.retries ?? 2;
    if (!Number.isInteger(this.retries) || this.retries < 0) {
      throw new RangeError(`retries: must be an integer >= 0, got ${options.retries}`);
    }
    this.waitForReady = options.waitForReady ?? false;
    this.fetch = options.fetch ?? fetch;
    this.grpcTarget = options.grpcTarget;
    this.credentials = options.grpcCredentials ?? grpc.credentials.createInsecure();
    const definition = protoLoader.loadSync(options.protoPath ?? PROTO, {
      keepCase: true,
      longs: Number, // seq and timestamps: exact up to 2^53
      defaults: true,
      oneofs: true,
    });
    this.service = (grpc.loadPackageDefinition(definition) as any).pepnet.v1.PoseService;
    if (this.grpcTarget) this.rpc = this.connect(this.grpcTarget);
  }

  close(): void {
    this.rpc?.close();
  }

  /**
   * One pose per window, in order; by default over gRPC when a target was given, else REST
   * protobuf. "json": REST JSON.
   */
  async predict(windows: Window | Window[], via?: Transport): Promise<Pose[]> {
    const batch = Array.isArray(windows) ? windows : [windows];
    if (batch.length === 0) return []; // a push that completed no window
    const how = via ?? (this.rpc ? "grpc" : "protobuf");
    if (how === "grpc") {
      const request = { windows: batch.map(encodeWindow) };
      const reply: any = await this.unary("Predict", request);
      return reply.poses.map(poseFromMessage);
    }
    if (how === "protobuf") {
      const body: Buffer = this.service.service.Predict.requestSerialize({ windows: batch.map(encodeWindow) });
      const reply = await this.rest("POST", "/v1/poses", body, "application/x-protobuf");
      const decoded = this.service.service.Predict.responseDeserialize(Buffer.from(reply as ArrayBuffer));
      return decoded.poses.map(poseFromMessage);
    }
    if (how !== "json") throw new RangeError(`via: must be "grpc", "protobuf" or "json", got ${JSON.stringify(via)}`);
    const reply: any = await this.rest("POST", "/v1/poses", { windows: batch.map(windowJson) });
    return reply.poses.map(poseFromJson);
  }

  /**
   * The Open Inference Protocol route (POST /v2/models/{name}/infer, as Triton and KServe take it):
   * the windows sampled to n = num_points here, by the shared rule, sent as FP32 [B, n, 3].
   */
  async infer(windows: Window[], n: number, model = "pepnet"): Promise<InferredPose[]> {
    if (windows.length === 0) return [];
    const data = new Float32Array(windows.length * n * 3);
    windows.forEach((w, i) => data.set(relativePoints(w, n), i * n * 3));
    const request = { inputs: [{ name: "events", datatype: "FP32", shape: [windows.length, n, 3], data: Array.from(data) }] };
    const reply: any = await this.rest("POST", `/v2/models/${encodeURIComponent(model)}/infer`, request);
    const out = (name: string) => reply.outputs.find((o: any) => o.name === name).data as number[];
    const [t, q, e] = [out("translation"), out("quaternion"), out("euler")];
    return windows.map((w, i) => ({
      seq: w.seq,
      timestampUs: timestampUs(w),
      translation: [t[3 * i], t[3 * i + 1], t[3 * i + 2]],
      quaternion: [q[4 * i], q[4 * i + 1], q[4 * i + 2], q[4 * i + 3]],
      euler: [e[3 * i], e[3 * i + 1], e[3 * i + 2]],
    }));
  }

  /** The served model and the server's limits (num_points, sensor_width, min_events, ...). */
  async modelInfo(): Promise<ModelInfo> {
    if (this.rpc) return (await this.unary("GetModelInfo", {})) as ModelInfo;
    return (await this.rest("GET", "/v1/model")) as ModelInfo;
  }

  /**
   * gRPC StreamPoses as a resumable session: one answer per window, in order, exactly once. A
   * window the server refuses yields a PoseError (its seq says which) and the stream goes on. When
   * the server drains, dies or restarts, the session reconnects (to this client's target, then
   * options.fallbackTargets in turn) and resends the unanswered windows; a window not answered
   * within options.windowTimeoutMs (by default this client's timeoutMs) yields a PoseError with
   * reason "gave_up". Windows are pulled lazily, at most options.maxInFlight unanswered. Leaving
   * the loop early cancels the call at once.
   */
  stream(windows: Iterable<Window> | AsyncIterable<Window>, options: StreamOptions = {}): StreamSession {
    if (!this.grpcTarget) throw new RangeError("grpcTarget: this client was made without a gRPC target");
    const connector = { connect: (t: string) => this.connect(t), metadata: () => this.metadata() };
    const { fallbackTargets = [], ...rest } = options;
    return new StreamSession(connector, windows, [this.grpcTarget, ...fallbackTargets], {
      windowTimeoutMs: this.timeoutMs,
      ...rest,
    });
  }

  /** Resolve once the server is ready (gRPC health SERVING, else REST /v2/health/ready 200). */
  async waitUntilReady(timeoutMs = 60_000, pollMs = 100): Promise<void> {
    const deadline = Date.now() + timeoutMs;
    let last = "no answer";
    for (;;) {
      try {
        if (this.rpc) {
          const rpc = this.rpc;
          const status = await new Promise<Buffer>((resolve, reject) =>
            rpc.makeUnaryRequest(
              "/grpc.health.v1.Health/Check",
              () => Buffer.alloc(0), // HealthCheckRequest{service: ""}
              (b: Buffer) => b,
              {},
              this.metadata(),
              { deadline: Date.now() + Math.max(50, Math.min(1000, deadline - Date.now())) },
              (err: grpc.ServiceError | null, r?: Buffer) => (err ? reject(err) : resolve(r!)),
            ),
          );
          if (status.equals(Buffer.from([8, 1]))) return; // HealthCheckResponse{status: SERVING}
          last = "gRPC health: not SERVING";
        } else {
          const r = await this.fetch(this.url + "/v2/health/ready", { signal: AbortSignal.timeout(1000) });
          if (r.status === 200) return;
          last = `HTTP ${r.status}`;
        }
      } catch (err) {
        last = (err as any)?.code !== undefined ? `gRPC status ${(err as any).code}` : String((err as Error).message);
      }
      if (Date.now() + pollMs > deadline) {
        throw new PoseError(`server: not ready within ${timeoutMs} ms (last: ${last})`, { reason: "not_ready" });
      }
      await new Promise((resolve) => setTimeout(resolve, pollMs));
    }
  }

  private connect(target: string): grpc.Client & Record<string, Function> {
    return new this.service(target, this.credentials, {
      "grpc.initial_reconnect_backoff_ms": 100,
      "grpc.max_reconnect_backoff_ms": 1000,
    });
  }

  private unary(method: string, request: unknown): Promise<unknown> {
    if (!this.rpc) throw new RangeError("grpcTarget: this client was made without a gRPC target");
    const rpc = this.rpc;
    return this.retrying((left) =>
      new Promise((resolve, reject) =>
        rpc[method](
          request,
          this.metadata(),
          { deadline: Date.now() + left, waitForReady: this.waitForReady },
          (err: any, r: unknown) => (err ? reject(grpcError(err)) : resolve(r)),
        ),
      ),
    );
  }

  /** call(ms left), again after a busy or not-ready answer while retries and time remain. */
  private async retrying<T>(call: (leftMs: number) => Promise<T>): Promise<T> {
    const deadline = Date.now() + this.timeoutMs;
    for (let attempt = 0; ; attempt++) {
      try {
        return await call(Math.max(1, deadline - Date.now()));
      } catch (err) {
        const busy = err instanceof PoseError && (BUSY.has(err.reason ?? "") || err.httpStatus === 429 || err.httpStatus === 503);
        if (!busy || attempt >= this.retries) throw err;
        const backoff = Math.min(2000, 50 * 2 ** attempt) * (0.8 + 0.4 * Math.random());
        const pause = Math.max(backoff, ((err as PoseError).retryAfterS ?? 0) * 1000 * (1 + 0.2 * Math.random()));
        if (Date.now() + pause >= deadline) throw err;
        await new Promise((resolve) => setTimeout(resolve, pause));
      }
    }
  }

  private metadata(): grpc.Metadata {
    const m = new grpc.Metadata();
    if (this.token) m.set("authorization", `Bearer ${this.token}`);
    return m;
  }

  private rest(method: string, route: string, body?: unknown, type = "application/json"): Promise<unknown> {
    if (!this.url) throw new RangeError("url: this client was made without a REST URL");
    const url = this.url;
    return this.retrying(async (left) => {
      const headers: Record<string, string> = {};
      if (method === "POST") headers["X-Timeout-Ms"] = String(Math.max(1, Math.round(left)));
      if (body !== undefined) headers["Content-Type"] = type;
      if (type !== "application/json") headers.Accept = type;
      if (this.token) headers.Authorization = `Bearer ${this.token}`;
      let r: Response;
      try {
        r = await this.fetch(url + route, {
          method,
          headers,
          body: body === undefined ? undefined : type === "application/json" ? JSON.stringify(body) : (body as Buffer),
          signal: AbortSignal.timeout(left),
        });
      } catch (err) {
        const cause = (err as any)?.cause?.code ?? (err as Error).message;
        throw new PoseError(`server: ${cause}`, { reason: "unavailable" });
      }
      const binary = r.ok && type !== "application/json";
      const raw = binary ? await r.arrayBuffer() : undefined;
      const text = binary ? "" : await r.text();
      if (raw) return raw;
      let parsed: any;
      try {
        parsed = JSON.parse(text);
      } catch {
        parsed = undefined;
      }
      if (r.ok) return parsed;
      throw new PoseError(parsed?.error ?? `HTTP ${r.status}: ${text.slice(0, 200)}`, {
        field: parsed?.field ?? undefined,
        reason: parsed?.reason ?? undefined,
        httpStatus: r.status,
        retryAfterS: retryAfter(r.headers.get("retry-after")),
      });
    });
  }
}

function windowJson(w: Window): Record<string, unknown> {
  const body: Record<string, unknown> = { t: Array.from(w.t), x: Array.from(w.x), y: Array.from(w.y) };
  if (w.p) body.p = Array.from(w.p);
  body.seq = w.seq;
  return body;
}

