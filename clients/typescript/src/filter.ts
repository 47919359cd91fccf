// PoseFilter: the one-euro filter over a stream of poses, the same rule as the reference
// (pepnet/filter.py, held to it by clients/vectors/filter.json; docs/CLIENTS.md, "Smoothing").
// Time is the pose's own timestamp; translation is filtered per axis, rotation on the manifold
// (increments as rotation vectors, q and -q the same input). No Node APIs: it runs in a browser.
import type { Pose } from "./pose";

/** The defaults (the reference's): chosen on 1.5 ms windows with the model's noise, see docs/CLIENTS.md. */
export const FILTER_DEFAULTS = {
  minCutoff: 2.0, // Hz, the cutoff when still: lower is smoother and lags more
  beta: 0.3, // cutoff added per unit of speed (Hz per m/s for translation, per rad/s for rotation)
  dCutoff: 4.0, // Hz, the cutoff of the speed estimate itself
  resetGapUs: 1_000_000, // a pose this long after the previous one starts the filter over
} as const;

export type Vec3 = [number, number, number];
export type Quat = [number, number, number, number]; // Hamilton, scalar last (x, y, z, w)

export interface PoseFilterOptions {
  minCutoff?: number;
  beta?: number;
  dCutoff?: number;
  resetGapUs?: number;
}

const alpha = (cutoffHz: number, dtS: number) => {
  const r = 2.0 * Math.PI * cutoffHz * dtS;
  return r / (r + 1.0);
};

/** Hamilton product a b. */
function mul(a: Quat, b: Quat): Quat {
  const [ax, ay, az, aw] = a;
  const [bx, by, bz, bw] = b;
  return [
    aw * bx + ax * bw + ay * bz - az * by,
    aw * by - ax * bz + ay * bw + az * bx,
    aw * bz + ax * by - ay * bx + az * bw,
    aw * bw - ax * bx - ay * by - az * bz,
  ];
}

/** a^-1 b, in the hemisphere w >= 0 (the shorter way round). */
function between(a: Quat, b: Quat): Quat {
  const d = mul([-a[0], -a[1], -a[2], a[3]], b);
  return d[3] >= 0.0 ? d : [-d[0], -d[1], -d[2], -d[3]];
}

/** Rotation vector (axis * angle, radians) of a unit quaternion with w >= 0. */
function log(q: Quat): Vec3 {
  const n = Math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2]);
  if (n === 0.0) return [0, 0, 0];
  const s = (2.0 * Math.atan2(n, q[3])) / n;
  return [q[0] * s, q[1] * s, q[2] * s];
}

function exp(r: Vec3): Quat {
  const angle = Math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2]);
  if (angle === 0.0) return [0, 0, 0, 1];
  const s = Math.sin(angle / 2.0) / angle;
  return [r[0] * s, r[1] * s, r[2] * s, Math.cos(angle / 2.0)];
}

function vector3(x: ArrayLike<number>): Vec3 {
  if (x.length !== 3) throw new RangeError(`translation: must hold 3 numbers, got ${x.length}`);
  const v: Vec3 = [x[0], x[1], x[2]];
  if (!v.every(Number.isFinite)) throw new RangeError(`translation: must be finite, got [${v.join(", ")}]`);
  return v;
}

function unit(q: ArrayLike<number>): Quat {
  if (q.length !== 4) throw new RangeError(`quaternion: must hold 4 numbers (x, y, z, w), got ${q.length}`);
  const norm = Math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  if (!Number.isFinite(norm) || norm === 0.0) {
    throw new RangeError(`quaternion: must be finite with a nonzero norm, got [${Array.from(q).join(", ")}]`);
  }
  return [q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm];
}

/** scipy's extrinsic 'xyz' Euler angles (radians) of a unit quaternion: the convention of Pose.euler. */
export function eulerXyz(q: ArrayLike<number>): Vec3 {
  const [x, y, z, w] = [q[0], q[1], q[2], q[3]];
  const sinY = 2.0 * (w * y - x * z);
  return [
    Math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)),
    Math.asin(Math.min(1.0, Math.max(-1.0, sinY))),
    Math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)),
  ];
}

/** A one-euro filter over one stream of poses; update() them in stream order. */
export class PoseFilter {
  readonly minCutoff: number;
  readonly beta: number;
  readonly dCutoff: number;
  readonly resetGapUs: number;
  private tUs: number | null = null;
  private x: Vec3 = [0, 0, 0];
  private xRaw: Vec3 = [0, 0, 0];
  private dx: Vec3 = [0, 0, 0];
  private q: Quat = [0, 0, 0, 1];
  private qRaw: Quat = [0, 0, 0, 1];
  private w: Vec3 = [0, 0, 0];

  constructor(options: PoseFilterOptions = {}) {
    const d = FILTER_DEFAULTS;
    const { minCutoff = d.minCutoff, beta = d.beta, dCutoff = d.dCutoff, resetGapUs = d.resetGapUs } = options;
    for (const [name, value] of [["minCutoff", minCutoff], ["dCutoff", dCutoff], ["resetGapUs", resetGapUs]] as const) {
      if (!(value > 0)) throw new RangeError(`${name}: must be > 0, got ${value}`);
    }
    if (!(beta >= 0)) throw new RangeError(`beta: must be >= 0, got ${beta}`);
    if (!Number.isSafeInteger(resetGapUs)) throw new RangeError(`resetGapUs: must be an integer, got ${resetGapUs}`);
    this.minCutoff = minCutoff;
    this.beta = beta;
    this.dCutoff = dCutoff;
    this.resetGapUs = resetGapUs;
  }

  /** Forget the stream: the next pose starts the filter over. */
  reset(): void {
    this.tUs = null;
  }

  /** The filtered translation and quaternion after the pose at tUs (integer microseconds). */
  update(tUs: number, translation: ArrayLike<number>, quaternion: ArrayLike<number>): [Vec3, Quat] {
    if (!Number.isSafeInteger(tUs)) throw new RangeError(`t_us: must be integer microseconds, got ${tUs}`);
    const x = vector3(translation);
    const q = unit(quaternion);
    if (this.tUs === null || tUs < this.tUs || tUs - this.tUs > this.resetGapUs) {
      this.tUs = tUs;
      this.x = this.xRaw = x;
      this.dx = [0, 0, 0];
      this.q = this.qRaw = q;
      this.w = [0, 0, 0];
      return [[...x], [...q]];
    }
    if (tUs > this.tUs) {
      const dt = (tUs - this.tUs) * 1e-6;
      const aD = alpha(this.dCutoff, dt);
      const dx = this.dx.map((d, i) => d + aD * ((x[i] - this.xRaw[i]) / dt - d)) as Vec3;
      this.x = this.x.map((f, i) => f + alpha(this.minCutoff + this.beta * Math.abs(dx[i]), dt) * (x[i] - f)) as Vec3;
      this.dx = dx;
      const step = log(between(this.qRaw, q));
      const w = this.w.map((v, i) => v + aD * (step[i] / dt - v)) as Vec3;
      const a = alpha(this.minCutoff + this.beta * Math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]), dt);
      const toward = log(between(this.q, q));
      const f = mul(this.q, exp([a * toward[0], a * toward[1], a * toward[2]]));
      const n = Math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2] + f[3] * f[3]);
      this.q = [f[0] / n, f[1] / n, f[2] / n, f[3] / n];
      this.w = w;
      this.tUs = tUs;
      this.xRaw = x;
      this.qRaw = q;
    }
    const f = this.q;
    const same = f[0] * q[0] + f[1] * q[1] + f[2] * q[2] + f[3] * q[3] >= 0.0;
    return [[...this.x], same ? [...f] : [-f[0], -f[1], -f[2], -f[3]]];
  }

  /** The pose with its translation and quaternion filtered and its Euler angles those of the result. */
  apply(pose: Pose): Pose {
    const [translation, quaternion] = this.update(pose.timestampUs, pose.translation, pose.quaternion);
    return { ...pose, translation, quaternion, euler: eulerXyz(quaternion) };
  }
}
