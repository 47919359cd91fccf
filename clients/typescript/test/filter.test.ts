// PoseFilter against the shared vectors (clients/vectors/filter.json, which generate.py makes from
// the reference, pepnet/filter.py): every stream gives the reference's poses to 1e-12, and the
// refusals name the field and the rule as the other SDKs do.
import { test } from "node:test";
import * as assert from "node:assert/strict";
import { readFileSync } from "node:fs";
import * as path from "node:path";
import { FILTER_DEFAULTS, PoseFilter, eulerXyz, type Pose } from "../src";
import { VECTORS } from "./support";

const vectors = JSON.parse(readFileSync(path.join(VECTORS, "filter.json"), "utf8"));

function assertNear(got: number[], want: number[], what: string): void {
  assert.equal(got.length, want.length, what);
  got.forEach((v, i) => assert.ok(Math.abs(v - want[i]) <= 1e-12, `${what}[${i}]: ${v} vs ${want[i]}`));
}

for (const c of vectors.cases) {
  test(`PoseFilter matches the vectors: ${c.name}`, () => {
    const p = c.params;
    const f = new PoseFilter({ minCutoff: p.min_cutoff, beta: p.beta, dCutoff: p.d_cutoff, resetGapUs: p.reset_gap_us });
    c.t_us.forEach((t: number, i: number) => {
      const [x, q] = f.update(t, c.translation[i], c.quaternion[i]);
      assertNear(x, c.out_translation[i], `pose ${i} translation`);
      assertNear(q, c.out_quaternion[i], `pose ${i} quaternion`);
      assertNear(eulerXyz(q), c.out_euler[i], `pose ${i} euler`);
    });
  });
}

test("PoseFilter refuses what the vectors refuse", () => {
  for (const r of vectors.refusals) {
    assert.throws(() => new PoseFilter().update(0, r.translation, r.quaternion), (err: Error) => {
      assert.equal(err.name, "RangeError");
      assert.ok(err.message.startsWith(`${r.error}, got `), err.message);
      return true;
    });
  }
});

test("PoseFilter refuses bad parameters and values with the field and the rule", () => {
  assert.throws(() => new PoseFilter({ minCutoff: 0 }), { message: "minCutoff: must be > 0, got 0" });
  assert.throws(() => new PoseFilter({ beta: -1 }), { message: "beta: must be >= 0, got -1" });
  assert.throws(() => new PoseFilter({ resetGapUs: 1.5 }), { message: "resetGapUs: must be an integer, got 1.5" });
  assert.throws(() => new PoseFilter().update(0.5, [0, 0, 0], [0, 0, 0, 1]), { message: "t_us: must be integer microseconds, got 0.5" });
  assert.throws(() => new PoseFilter().update(0, [0, NaN, 0], [0, 0, 0, 1]), /^RangeError: translation: must be finite/);
  assert.deepEqual(FILTER_DEFAULTS, { minCutoff: 2, beta: 0.3, dCutoff: 4, resetGapUs: 1_000_000 });
});

test("apply smooths translation and rotation and keeps the window's fields", () => {
  const f = new PoseFilter();
  const pose = (seq: number, t: number, x: number, angle: number): Pose => ({
    seq, timestampUs: t, translation: [x, 0, 0], quaternion: [0, 0, Math.sin(angle / 2), Math.cos(angle / 2)],
    euler: [9, 9, 9], computeUs: 21, queueUs: 22, batchSize: 4,
  }); // prettier-ignore
  assert.deepEqual(f.apply(pose(7, 1000, 0, 0)).translation, [0, 0, 0]);
  const out = f.apply(pose(8, 2500, 0.1, 0.2));
  assert.deepEqual([out.seq, out.timestampUs, out.computeUs, out.queueUs, out.batchSize], [8, 2500, 21, 22, 4]);
  assert.ok(out.translation[0] > 0 && out.translation[0] < 0.1);
  assert.ok(out.euler[2] > 0 && out.euler[2] < 0.2);
  assert.deepEqual(out.euler, eulerXyz(out.quaternion));
});
