// The 3D view, in a 2D canvas: paths and the camera's frustum, projected in perspective from an orbit
// around the paths' centre (drag to turn, wheel to zoom, double-click to reset). Poses are the
// camera in the world: translation in metres, quaternion (x, y, z, w) turning camera axes (x right,
// y down, z forward) into world axes.

const COLOURS = { pred: "#e8590c", truth: "#2b8a3e", camera: "#1c7ed6", axes: ["#c92a2a", "#2f9e44", "#1971c2"] };
const HOME = { yaw: -0.7, pitch: 0.45, zoom: 1 };

/** The world-frame point of camera-frame point v under quaternion q = (x, y, z, w). */
export function rotate([x, y, z, w], [vx, vy, vz]) {
  // v + 2 w (u x v) + 2 u x (u x v), u = (x, y, z)
  const cx = y * vz - z * vy, cy = z * vx - x * vz, cz = x * vy - y * vx;
  return [
    vx + 2 * (w * cx + y * cz - z * cy),
    vy + 2 * (w * cy + z * cx - x * cz),
    vz + 2 * (w * cz + x * cy - y * cx),
  ];
}

export class TrajectoryView {
  constructor(canvas) {
    this.canvas = canvas;
    this.paths = { pred: [], truth: [] }; // [x, y, z] points
    this.camera = null; // the last pose: { translation, quaternion }
    Object.assign(this, HOME);
    this.listen();
  }

  set(paths, camera) {
    this.paths = paths;
    this.camera = camera;
    this.redraw();
  }

  /** Draw on the next frame (many poses per frame draw once). */
  redraw() {
    if (this.pending) return;
    this.pending = requestAnimationFrame(() => {
      this.pending = 0;
      this.draw();
    });
  }

  /** The drawn predicted path in viewport CSS pixels (what the browser test looks for). */
  screenPoints() {
    const box = this.canvas.getBoundingClientRect();
    const k = box.width / this.canvas.width;
    const project = this.projector();
    return this.paths.pred.map((p) => {
      const [x, y] = project(p);
      return [box.left + x * k, box.top + y * k];
    });
  }

  projector() {
    const { width: W, height: H } = this.canvas;
    const all = [...this.paths.pred, ...this.paths.truth];
    const lo = [0, 1, 2].map((i) => Math.min(...all.map((p) => p[i])));
    const hi = [0, 1, 2].map((i) => Math.max(...all.map((p) => p[i])));
    const centre = all.length ? lo.map((v, i) => (v + hi[i]) / 2) : [0, 0, 0];
    const radius = Math.max(0.05, ...all.map((p) => Math.hypot(p[0] - centre[0], p[1] - centre[1], p[2] - centre[2])));
    [this.centre, this.radius] = [centre, radius];
    const [cy, sy, cp, sp] = [Math.cos(this.yaw), Math.sin(this.yaw), Math.cos(this.pitch), Math.sin(this.pitch)];
    const eye = 4 * radius; // the eye's distance from the centre
    const scale = ((0.42 * Math.min(W, H)) / radius) * this.zoom;
    return ([x, y, z]) => {
      const [dx, dy, dz] = [x - centre[0], y - centre[1], z - centre[2]];
      const right = cy * dx - sy * dy;
      const ahead = sy * dx + cy * dy;
      const up = dz * cp - ahead * sp;
      const depth = ahead * cp + dz * sp;
      const s = (scale * eye) / Math.max(eye + depth, 1e-3 * eye);
      return [W / 2 + right * s, H / 2 - up * s];
    };
  }

  draw() {
    const c = this.canvas;
    const dpr = window.devicePixelRatio || 1;
    const [w, h] = [Math.round(c.clientWidth * dpr), Math.round(c.clientHeight * dpr)];
    if (w && h && (c.width !== w || c.height !== h)) [c.width, c.height] = [w, h];
    const g = c.getContext("2d");
    g.clearRect(0, 0, c.width, c.height);
    const project = this.projector();
    const r = this.radius;
    g.lineWidth = 1.5 * dpr;
    g.lineJoin = "round";
    const line = (points, colour) => {
      if (points.length < 2) return;
      g.strokeStyle = colour;
      g.beginPath();
      points.map(project).forEach(([x, y], i) => (i ? g.lineTo(x, y) : g.moveTo(x, y)));
      g.stroke();
    };
    // World axes through the centre of the view, a third of its radius long.
    const o = this.centre;
    COLOURS.axes.forEach((colour, i) => {
      const end = [...o];
      end[i] += r / 3;
      line([o, end], colour);
      const [x, y] = project(end);
      g.fillStyle = colour;
      g.font = `${11 * dpr}px sans-serif`;
      g.fillText("xyz"[i], x + 3 * dpr, y);
    });
    g.lineWidth = 2.5 * dpr;
    line(this.paths.pred, COLOURS.pred);
    g.fillStyle = COLOURS.pred;
    for (const p of this.paths.pred) {
      const [x, y] = project(p);
      g.fillRect(x - 1.5 * dpr, y - 1.5 * dpr, 3 * dpr, 3 * dpr);
    }
    g.lineWidth = 2 * dpr;
    line(this.paths.truth, COLOURS.truth); // on top: the thinner line stays visible
    if (this.camera) this.frustum(g, project, 0.25 * r, dpr);
  }

  /** The camera at the last pose: its centre, the image rectangle ahead of it, a mark at the top. */
  frustum(g, project, size, dpr) {
    const { translation: t, quaternion: q } = this.camera;
    const at = (v) => project(rotate(q, v).map((a, i) => a * size + t[i]));
    const corners = [[-0.5, -0.375, 1], [0.5, -0.375, 1], [0.5, 0.375, 1], [-0.5, 0.375, 1]].map(at);
    const eye = project(t);
    g.strokeStyle = COLOURS.camera;
    g.lineWidth = 2 * dpr;
    g.beginPath();
    for (const [x, y] of corners) g.moveTo(eye[0], eye[1]), g.lineTo(x, y);
    corners.forEach(([x, y], i) => (i ? g.lineTo(x, y) : g.moveTo(x, y)));
    g.closePath();
    const top = [[-0.15, -0.375, 1], [0, -0.6, 1], [0.15, -0.375, 1]].map(at); // image up (camera -y)
    top.forEach(([x, y], i) => (i ? g.lineTo(x, y) : g.moveTo(x, y)));
    g.stroke();
  }

  listen() {
    const c = this.canvas;
    let drag = null;
    c.addEventListener("pointerdown", (e) => {
      drag = { x: e.clientX, y: e.clientY, yaw: this.yaw, pitch: this.pitch };
      c.setPointerCapture(e.pointerId);
    });
    c.addEventListener("pointermove", (e) => {
      if (!drag) return;
      this.yaw = drag.yaw + (e.clientX - drag.x) * 0.01;
      this.pitch = Math.max(-1.5, Math.min(1.5, drag.pitch + (e.clientY - drag.y) * 0.01));
      this.redraw();
    });
    c.addEventListener("pointerup", () => (drag = null));
    c.addEventListener(
      "wheel",
      (e) => {
        e.preventDefault();
        this.zoom *= Math.exp(-e.deltaY * 0.001);
        this.redraw();
      },
      { passive: false },
    );
    c.addEventListener("dblclick", () => {
      Object.assign(this, HOME);
      this.redraw();
    });
    new ResizeObserver(() => this.redraw()).observe(c);
  }
}
