// Axial, coronal and sagittal panes of the input volume in patient orientation, the label volume over them
// (bone colours, adjustable opacity), window/level (drag with the right mouse button or Shift, or presets) and
// a shared cursor in voxel coordinates.
//
// Orientation: each voxel axis is matched to the world (RAS) axis it points along most (nearest-axis
// reslicing, exact for non-oblique scans); panes follow the radiological convention: axial and coronal show
// the patient's right on the screen's left, the sagittal pane anterior on the left; the letters at the edges
// say which way each side of a pane points.
import { applyAffine, invertAffine } from "./nifti.js";

function percentile(data, q) {
  const step = Math.max(1, Math.floor(data.length / 200000));
  const sample = [];
  for (let i = 0; i < data.length; i += step) sample.push(data[i]);
  sample.sort((a, b) => a - b);
  return sample[Math.min(sample.length - 1, Math.floor(q * sample.length))];
}

// Per pane: the world axis of its normal, and the world axis and direction (+1: toward R/A/S) that runs
// left-to-right and bottom-to-top on screen.
export const PANES = [
  { name: "axial", normal: 2, right: [0, -1], up: [1, +1] },
  { name: "coronal", normal: 1, right: [0, -1], up: [2, +1] },
  { name: "sagittal", normal: 0, right: [1, -1], up: [2, +1] },
];
const LETTERS = [["L", "R"], ["P", "A"], ["I", "S"]]; // world axis -> [negative, positive] end

/** For each voxel axis: the world axis it runs along most and its sign there. */
export function voxelAxes(affine) {
  const out = [];
  const used = new Set();
  const columns = [0, 1, 2].map((c) => [0, 1, 2].map((r) => affine[r][c]));
  // Greedy by how clearly a column points along one world axis, so that three columns take three axes.
  const order = [0, 1, 2].sort((a, b) => Math.max(...columns[b].map(Math.abs)) / Math.hypot(...columns[b])
    - Math.max(...columns[a].map(Math.abs)) / Math.hypot(...columns[a]));
  for (const c of order) {
    const w = [0, 1, 2].filter((r) => !used.has(r)).sort((a, b) => Math.abs(columns[c][b]) - Math.abs(columns[c][a]))[0];
    used.add(w);
    out[c] = { world: w, sign: Math.sign(columns[c][w]) || 1 };
  }
  return out;
}

export const PRESETS = {
  auto: (s) => [s.p01, s.p995], // 1st to 99.5th percentile
  full: (s) => [s.min, s.max],
  soft: (s) => [s.p01, s.p01 + 0.5 * (s.p995 - s.p01)], // brighter: low-signal bone against soft tissue
};

export class SliceView {
  constructor(canvases, sliders, { onCursor, markers = [], onWindow }) {
    this.canvases = canvases;
    this.sliders = sliders;
    this.markers = markers;
    this.onCursor = onCursor;
    this.onWindow = onWindow;
    this.opacity = 0.55;
    this.volume = null;
    this.labels = null;
    this.colours = new Map();
    canvases.forEach((canvas, pane) => {
      canvas.addEventListener("click", (e) => { if (!e.shiftKey) this.clickSlice(pane, e); });
      canvas.addEventListener("keydown", (e) => this.keySlice(pane, e));
      canvas.addEventListener("contextmenu", (e) => e.preventDefault());
      canvas.addEventListener("pointerdown", (e) => this.startWindowDrag(e));
    });
    sliders.forEach((slider, pane) => slider.addEventListener("input", () => {
      this.cursor[this.layout[pane].normal] = Number(slider.value);
      this.changed();
    }));
  }

  /** volume, labels: {dims, affine, data}; colours: Map label value -> [r, g, b] 0..255. */
  show(volume, labels, colours) {
    this.volume = volume;
    this.labels = labels && labels.dims.every((d, i) => d === volume.dims[i]) ? labels : null;
    this.colours = colours;
    let min = Infinity, max = -Infinity;
    for (const x of volume.data) { if (x < min) min = x; if (x > max) max = x; }
    this.stats = { min, max, p01: percentile(volume.data, 0.01), p995: percentile(volume.data, 0.995) };
    this.inverse = invertAffine(volume.affine);
    this.spacing = [0, 1, 2].map((c) => Math.hypot(volume.affine[0][c], volume.affine[1][c], volume.affine[2][c]));
    this.layout = this.paneLayout(voxelAxes(volume.affine));
    this.cursor = this.labelCentre() || volume.dims.map((d) => Math.floor(d / 2));
    this.sliders.forEach((s, pane) => { s.max = String(volume.dims[this.layout[pane].normal] - 1); });
    this.markers.forEach((box, pane) => this.writeMarkers(box, PANES[pane]));
    this.setPreset("auto");
  }

  /** Per pane, in voxel terms: the slice axis, the voxel axes across and up the screen, and their flips. */
  paneLayout(axes) {
    const voxelOf = (world) => axes.findIndex((a) => a.world === world);
    return PANES.map((pane) => {
      const u = voxelOf(pane.right[0]), v = voxelOf(pane.up[0]);
      return { normal: voxelOf(pane.normal), u, v,
        flipU: axes[u].sign !== pane.right[1], flipV: axes[v].sign !== pane.up[1] };
    });
  }

  writeMarkers(box, pane) {
    if (!box) return;
    const end = (axis, dir) => LETTERS[axis][dir > 0 ? 1 : 0];
    const text = { left: end(pane.right[0], -pane.right[1]), right: end(pane.right[0], pane.right[1]),
      top: end(pane.up[0], pane.up[1]), bottom: end(pane.up[0], -pane.up[1]) };
    for (const [side, letter] of Object.entries(text)) box.querySelector(`.${side}`).textContent = letter;
  }

  setPreset(name) {
    const [lo, hi] = PRESETS[name](this.stats);
    this.setWindow(lo, hi);
  }

  /** Display window [lo, hi] in the volume's units (what maps to black and to white). */
  setWindow(lo, hi) {
    this.lo = lo;
    this.hi = hi > lo ? hi : lo + 1e-6 * Math.max(1, Math.abs(lo)) + 1e-6;
    this.onWindow?.({ level: (this.lo + this.hi) / 2, width: this.hi - this.lo });
    if (this.cursor) this.changed();
  }

  startWindowDrag(event) {
    if (!this.volume || !(event.button === 2 || event.shiftKey)) return;
    event.preventDefault();
    const canvas = event.currentTarget;
    canvas.setPointerCapture(event.pointerId);
    const start = { x: event.clientX, y: event.clientY, lo: this.lo, hi: this.hi };
    const range = Math.max(1e-6, this.stats.max - this.stats.min);
    const move = (e) => {
      // Right: wider window; up: brighter (lower level), as in most DICOM viewers.
      const width = Math.max(range / 1000, (start.hi - start.lo) + ((e.clientX - start.x) / 300) * range);
      const level = (start.hi + start.lo) / 2 + ((e.clientY - start.y) / 300) * range;
      this.setWindow(level - width / 2, level + width / 2);
    };
    const stop = () => {
      canvas.removeEventListener("pointermove", move);
      canvas.removeEventListener("pointerup", stop);
    };
    canvas.addEventListener("pointermove", move);
    canvas.addEventListener("pointerup", stop);
  }

  labelCentre() {
    if (!this.labels) return null;
    const [ni, nj] = this.labels.dims;
    const sum = [0, 0, 0];
    let count = 0;
    const d = this.labels.data;
    for (let idx = 0; idx < d.length; idx += 7) {
      if (d[idx] > 0) {
        sum[0] += idx % ni; sum[1] += Math.floor(idx / ni) % nj; sum[2] += Math.floor(idx / (ni * nj));
        count++;
      }
    }
    return count ? sum.map((s) => Math.round(s / count)) : null;
  }

  setOpacity(value) { this.opacity = value; this.draw(); }

  /** Move the cursor to a world point (mm); ignored when it falls outside the grid. */
  setCursorWorld(p) {
    if (!this.volume) return;
    const ijk = applyAffine(this.inverse, p).map(Math.round);
    if (ijk.some((v, a) => v < 0 || v >= this.volume.dims[a])) return;
    this.cursor = ijk;
    this.changed();
  }

  changed() {
    this.sliders.forEach((s, pane) => { s.value = String(this.cursor[this.layout[pane].normal]); });
    this.draw();
    const world = applyAffine(this.volume.affine, this.cursor);
    const label = this.labels ? this.labels.data[this.index(this.cursor)] : 0;
    this.onCursor?.({ ijk: [...this.cursor], world, label });
  }

  index([i, j, k]) {
    const [ni, nj] = this.volume.dims;
    return i + ni * (j + nj * k);
  }

  draw() {
    if (!this.volume) return;
    this.canvases.forEach((canvas, pane) => this.drawSlice(canvas, this.layout[pane]));
  }

  /** Screen pixel (x, y) of a pane -> voxel index along its across (u) and up (v) axes. */
  voxelOfPixel(lay, x, y) {
    const w = this.volume.dims[lay.u], h = this.volume.dims[lay.v];
    const up = h - 1 - y; // screen y grows downward
    return [lay.flipU ? w - 1 - x : x, lay.flipV ? h - 1 - up : up];
  }

  drawSlice(canvas, lay) {
    const dims = this.volume.dims;
    const w = dims[lay.u], h = dims[lay.v];
    canvas.width = w;
    canvas.height = h;
    canvas.style.aspectRatio = `${w * this.spacing[lay.u]} / ${h * this.spacing[lay.v]}`;
    const ctx = canvas.getContext("2d");
    const image = ctx.createImageData(w, h);
    const p = [0, 0, 0];
    p[lay.normal] = this.cursor[lay.normal];
    const scale = 255 / (this.hi - this.lo);
    const data = this.volume.data, labels = this.labels?.data;
    for (let y = 0; y < h; y++) {
      for (let x = 0; x < w; x++) {
        [p[lay.u], p[lay.v]] = this.voxelOfPixel(lay, x, y);
        const idx = this.index(p);
        let g = (data[idx] - this.lo) * scale;
        g = g < 0 ? 0 : g > 255 ? 255 : g;
        let r = g, gr = g, b = g;
        const lab = labels ? labels[idx] : 0;
        if (lab > 0) {
          const c = this.colours.get(lab) || [255, 0, 0];
          r = r * (1 - this.opacity) + c[0] * this.opacity;
          gr = gr * (1 - this.opacity) + c[1] * this.opacity;
          b = b * (1 - this.opacity) + c[2] * this.opacity;
        }
        const o = 4 * (y * w + x);
        image.data[o] = r; image.data[o + 1] = gr; image.data[o + 2] = b; image.data[o + 3] = 255;
      }
    }
    ctx.putImageData(image, 0, 0);
    // cursor cross-hair at the cursor voxel's pixel
    const cu = this.cursor[lay.u], cv = this.cursor[lay.v];
    const cx = (lay.flipU ? w - 1 - cu : cu) + 0.5;
    const cy = h - 1 - (lay.flipV ? h - 1 - cv : cv) + 0.5;
    ctx.strokeStyle = "rgba(255, 212, 0, 0.9)";
    ctx.lineWidth = Math.max(1, w / 256);
    ctx.beginPath();
    ctx.moveTo(cx, 0); ctx.lineTo(cx, h); ctx.moveTo(0, cy); ctx.lineTo(w, cy);
    ctx.stroke();
  }

  clickSlice(pane, event) {
    if (!this.volume) return;
    const lay = this.layout[pane];
    const w = this.volume.dims[lay.u], h = this.volume.dims[lay.v];
    const r = event.currentTarget.getBoundingClientRect();
    const x = Math.min(w - 1, Math.max(0, Math.floor(((event.clientX - r.left) / r.width) * w)));
    const y = Math.min(h - 1, Math.max(0, Math.floor(((event.clientY - r.top) / r.height) * h)));
    [this.cursor[lay.u], this.cursor[lay.v]] = this.voxelOfPixel(lay, x, y);
    this.changed();
  }

  keySlice(pane, event) {
    const delta = { ArrowUp: 1, ArrowRight: 1, ArrowDown: -1, ArrowLeft: -1, PageUp: 10, PageDown: -10 }[event.key];
    if (!delta || !this.volume) return;
    event.preventDefault();
    const axis = this.layout[pane].normal;
    this.cursor[axis] = Math.min(this.volume.dims[axis] - 1, Math.max(0, this.cursor[axis] + delta));
    this.changed();
  }
}
