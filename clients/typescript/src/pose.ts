// What the server answers: typed poses and the one error type of the SDK.
import * as grpc from "@grpc/grpc-js";

const STATUS_NAMES: Record<number, string> = Object.fromEntries(Object.entries(grpc.status).map(([k, v]) => [v, k]));

/** The camera pose at a window's last event. */
export interface Pose {
  seq: number; // the window's seq, as sent
  timestampUs: number; // the window's last timestamp
  translation: [number, number, number]; // metres
  quaternion: [number, number, number, number]; // Hamilton, scalar last (x, y, z, w)
  euler: [number, number, number]; // radians, the model's Euler angles (x, y, z)
  computeUs: number; // the server's model time for the batch that held this window
  queueUs: number; // time the window waited in the server's batching queue
  batchSize: number; // windows in that batch
}

/** The server refused a request or a window (or could not be reached). */
export class PoseError extends Error {
  readonly field?: string; // the offending field, e.g. "windows[1].x"
  readonly reason?: string; // the server's error kind, e.g. "invalid_argument", "unauthenticated", "unavailable"
  readonly httpStatus?: number;
  readonly grpcCode?: grpc.status;
  readonly seq?: number; // the window's number, for an error inside a stream
  readonly retryAfterS?: number; // the server's hint when it was busy or not ready (Retry-After)

  constructor(message: string, info: Omit<Partial<PoseError>, "message" | "name"> = {}) {
    super(message);
    this.name = "PoseError";
    Object.assign(this, info);
  }
}

export function poseFromJson(d: any): Pose {
  return {
    seq: d.seq,
    timestampUs: d.timestamp_us,
    translation: d.translation,
    quaternion: d.quaternion,
    euler: d.euler,
    computeUs: d.compute_us,
    queueUs: d.queue_us,
    batchSize: d.batch_size,
  };
}

export function poseFromMessage(m: any): Pose {
  const { translation: t, quaternion: q, euler: e } = m;
  return poseFromJson({ ...m, translation: [t.x, t.y, t.z], quaternion: [q.x, q.y, q.z, q.w], euler: [e.x, e.y, e.z] });
}

export function grpcError(err: grpc.ServiceError): PoseError {
  const first = (key: string) => err.metadata?.get(key)[0]?.toString();
  const reason = first("pepnet-reason") ?? STATUS_NAMES[err.code]?.toLowerCase();
  return new PoseError(err.details || err.message, {
    field: first("pepnet-field"),
    reason,
    grpcCode: err.code,
    retryAfterS: retryAfter(first("retry-after")),
  });
}

export function windowError(e: any): PoseError {
  const reason = e.reason || STATUS_NAMES[e.code]?.toLowerCase(); // the server's reason, where the wire has it
  return new PoseError(e.message, { field: e.field || undefined, reason, grpcCode: e.code, seq: e.seq });
}

/** Seconds from a Retry-After value (delay-seconds; an HTTP date is not worth parsing here). */
export function retryAfter(value: string | null | undefined): number | undefined {
  if (value == null || value.trim() === "") return undefined;
  const s = Number(value);
  return Number.isFinite(s) && s >= 0 ? s : undefined;
}
