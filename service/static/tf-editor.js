// voxlight transfer-function editor: the opacity curve of a transfer function over the volume's
// histogram, on a canvas.  Points are [value, r, g, b, alpha per mm] as the service takes them
// (POST .../render "tf"); the x axis is the volume's value range, the y axis opacity 0..1, the
// histogram is drawn on a log scale (air would flatten everything else).
//
//   drag a point: move it (between its neighbours)   click on the curve's area: add a point
//   double-click or right-click a point: remove it (two stay at least)
//   a point clicked or added is selected (ringed): setColour() colours it (the viewer's picker)
//   the first and last points of a TF of four or more only mark its value range (a Slicer
//   preset's -3024 / 3071; voxlight/transfer.py TransferFunction.window): no handles, so a
//   window that brings one into the histogram's range does not show it as a point to edit
//
// `onChange(points, final)` is called while dragging (final false) and once at the end;
// `onSelect(point or null)` when the selection changes.
//
// GradientOpacityEditor: the same curve editing for a TF's gradient opacity, points [magnitude per
// mm, factor] over 0..setMaximum()'s magnitude (the GPU's: a larger one reads the last point's).
"use strict";

(() => {
  const HIT_PX = 9;
  // the plot's margins in CSS pixels (the axis labels, 10 px high, under its base), in the canvas's
  // device pixels as drawn
  const PAD = { left: 6, right: 6, top: 8, bottom: 14 };
  const pad = () => {
    const d = window.devicePixelRatio || 1;
    return { left: PAD.left * d, right: PAD.right * d, top: PAD.top * d, bottom: PAD.bottom * d };
  };

  class TFEditor {
    constructor(canvas, onChange) {
      this.canvas = canvas;
      this.onChange = onChange;
      this.Y = 4;                 // a point's channel on the y axis: its opacity
      this.suffix = "";           // after the axis's largest value
      this.points = [];
      this.hist = null;           // {range: [lo, hi], counts: [...]}
      this.drag = null;           // index of the point being dragged
      this.selected = null;       // index of the point the colour picker colours
      this.onSelect = () => {};
      this.moved = false;
      canvas.addEventListener("pointerdown", (e) => this.down(e));
      canvas.addEventListener("pointermove", (e) => this.move(e));
      canvas.addEventListener("pointerup", (e) => this.up(e));
      canvas.addEventListener("pointercancel", (e) => this.up(e));
      canvas.addEventListener("dblclick", (e) => { e.preventDefault(); this.remove(this.hit(e)); });
      canvas.addEventListener("contextmenu", (e) => { e.preventDefault(); this.remove(this.hit(e)); });
      new ResizeObserver(() => this.draw()).observe(canvas);
    }

    setHistogram(h) { this.hist = h; this.draw(); }

    setPoints(points) {
      if (this.drag !== null) return;   // the user's drag wins over a frame that arrives meanwhile
      const before = this.points.length;
      this.points = points.map((p) => p.slice());
      if (this.selected !== null && (this.points.length !== before || this.selected >= this.points.length)) {
        this.select(null);   // another TF (a preset, a new volume): its points are not the one picked
      }
      this.draw();
    }
    select(i) {
      this.selected = i;
      this.onSelect(i === null ? null : this.points[i]);
    }
    // the selected point's colour, [r, g, b] in 0..1; `final` false while the picker moves
    setColour(rgb, final = true) {
      if (this.selected === null) return;
      this.points[this.selected].splice(1, 3, ...rgb);
      this.draw();
      this.onChange(this.points, final);
    }

    // --- geometry --------------------------------------------------------------
    range() {
      if (this.hist && this.hist.range[1] > this.hist.range[0]) return this.hist.range;
      const xs = this.points.map((p) => p[0]);
      return xs.length > 1 ? [Math.min(...xs), Math.max(...xs)] : [0, 1];
    }
    size() { return { w: this.canvas.width, h: this.canvas.height }; }
    toX(v) { const [lo, hi] = this.range(), { w } = this.size(); return pad().left + (v - lo) / (hi - lo) * (w - pad().left - pad().right); }
    toY(a) { const { h } = this.size(); return h - pad().bottom - a * (h - pad().top - pad().bottom); }
    fromX(x) { const [lo, hi] = this.range(), { w } = this.size(); return lo + (x - pad().left) / (w - pad().left - pad().right) * (hi - lo); }
    fromY(y) { const { h } = this.size(); return (h - pad().bottom - y) / (h - pad().top - pad().bottom); }
    local(e) {
      const r = this.canvas.getBoundingClientRect();
      return { x: (e.clientX - r.left) * this.canvas.width / r.width, y: (e.clientY - r.top) * this.canvas.height / r.height };
    }
    marker(i) { return this.points.length >= 4 && (i === 0 || i === this.points.length - 1); }
    hit(e) {
      const { x, y } = this.local(e);
      let best = null, bestD = HIT_PX * (this.canvas.width / this.canvas.getBoundingClientRect().width || 1);
      this.points.forEach((p, i) => {
        if (this.marker(i)) return;
        const d = Math.hypot(this.toX(p[0]) - x, this.toY(p[this.Y]) - y);
        if (d <= bestD) { best = i; bestD = d; }
      });
      return best;
    }
    at(v, c) {   // channel c (1..3 colour, 4 opacity) at value v: linear between points, clamped
      const pts = this.points;
      if (v <= pts[0][0]) return pts[0][c];
      for (let i = 1; i < pts.length; i++) {
        if (v <= pts[i][0]) return pts[i - 1][c] + (v - pts[i - 1][0]) / (pts[i][0] - pts[i - 1][0]) * (pts[i][c] - pts[i - 1][c]);
      }
      return pts[pts.length - 1][c];
    }
    colourAt(v) { return this.points.length ? [1, 2, 3].map((c) => this.at(v, c)) : [1, 1, 1]; }
    newPoint(v, a) { return [v, ...this.colourAt(v), a]; }   // coloured as the TF is there

    // --- interaction -----------------------------------------------------------
    down(e) {
      if (e.button !== 0) return;
      let i = this.hit(e);
      if (i === null) {   // a new point where the user clicked, coloured as the TF is there
        const { x, y } = this.local(e);
        const v = this.fromX(x), a = Math.min(1, Math.max(0, this.fromY(y)));
        if (this.points.some((p) => p[0] === v)) return;
        this.points.push(this.newPoint(v, a));
        this.points.sort((p, q) => p[0] - q[0]);
        i = this.points.findIndex((p) => p[0] === v);
        this.moved = true;
      } else {
        this.moved = false;
      }
      this.drag = i;
      this.select(i);
      this.canvas.setPointerCapture(e.pointerId);
      this.draw();
      if (this.moved) this.onChange(this.points, false);
    }
    move(e) {
      if (this.drag === null) return;
      const { x, y } = this.local(e), pts = this.points, i = this.drag;
      const [lo, hi] = this.range(), eps = (hi - lo) * 1e-4;
      const left = i > 0 ? pts[i - 1][0] + eps : -Infinity, right = i < pts.length - 1 ? pts[i + 1][0] - eps : Infinity;
      pts[i][0] = Math.min(right, Math.max(left, this.fromX(x)));
      pts[i][this.Y] = Math.min(1, Math.max(0, this.fromY(y)));
      this.moved = true;
      this.draw();
      this.onChange(pts, false);
    }
    up(e) {
      if (this.drag === null) return;
      this.drag = null;
      if (this.moved) this.onChange(this.points, true);
    }
    remove(i) {
      if (i === null || this.points.length <= 2) return;
      this.points.splice(i, 1);
      if (this.selected !== null) this.select(this.selected === i ? null : this.selected - (this.selected > i));
      this.draw();
      this.onChange(this.points, true);
    }

    // --- drawing -----------------------------------------------------------------
    draw() {
      const c = this.canvas, dpr = window.devicePixelRatio || 1;
      const cw = Math.round(c.clientWidth * dpr), ch = Math.round(c.clientHeight * dpr);
      if (cw > 0 && ch > 0 && (c.width !== cw || c.height !== ch)) { c.width = cw; c.height = ch; }
      const g = c.getContext("2d"), { w, h } = this.size();
      g.clearRect(0, 0, w, h);
      g.fillStyle = "#0c0f13";
      g.fillRect(0, 0, w, h);
      const base = h - pad().bottom;
      if (this.hist) {   // log-scaled histogram
        const n = this.hist.counts.length, top = Math.log1p(Math.max(...this.hist.counts)) || 1;
        g.fillStyle = "#3a4452";
        const bw = (w - pad().left - pad().right) / n;
        this.hist.counts.forEach((k, i) => {
          const bh = Math.log1p(k) / top * (h - pad().top - pad().bottom);
          g.fillRect(pad().left + i * bw, base - bh, Math.max(1, bw - 0.5), bh);
        });
      }
      const pts = this.points;
      if (pts.length) {
        const [lo, hi] = this.range();
        const grad = g.createLinearGradient(pad().left, 0, w - pad().right, 0);
        for (let k = 0; k <= 16; k++) {
          const [r, gg, b] = this.colourAt(lo + (hi - lo) * k / 16);
          grad.addColorStop(k / 16, `rgba(${r * 255},${gg * 255},${b * 255},0.45)`);
        }
        const path = () => {
          g.beginPath();
          g.moveTo(this.toX(lo), this.toY(this.alphaAt(lo)));
          for (const p of pts) if (p[0] > lo && p[0] < hi) g.lineTo(this.toX(p[0]), this.toY(p[this.Y]));
          g.lineTo(this.toX(hi), this.toY(this.alphaAt(hi)));
        };
        path(); g.lineTo(this.toX(hi), base); g.lineTo(this.toX(lo), base); g.closePath();
        g.fillStyle = grad; g.fill();
        path(); g.strokeStyle = "#d9dee5"; g.lineWidth = 1.5 * dpr; g.stroke();
        for (const [i, p] of pts.entries()) {
          if (p[0] < lo || p[0] > hi || this.marker(i)) continue;
          g.beginPath();
          g.arc(this.toX(p[0]), this.toY(p[this.Y]), 4.5 * dpr, 0, 2 * Math.PI);
          g.fillStyle = `rgb(${p[1] * 255},${p[2] * 255},${p[3] * 255})`;
          g.fill();
          g.strokeStyle = "#fff"; g.lineWidth = 1 * dpr; g.stroke();
        }
        const sel = this.selected !== null ? pts[this.selected] : null;
        if (sel && sel[0] >= lo && sel[0] <= hi) {   // the point the colour picker colours
          g.beginPath();
          g.arc(this.toX(sel[0]), this.toY(sel[this.Y]), 8 * dpr, 0, 2 * Math.PI);
          g.strokeStyle = "#4fa3ff"; g.lineWidth = 2 * dpr; g.stroke();
        }
        g.fillStyle = "#8a94a3";
        g.font = `${10 * dpr}px system-ui, sans-serif`;
        g.fillText(String(Math.round(lo)), pad().left, h - 2 * dpr);
        const label = String(Math.round(hi)) + this.suffix;
        g.fillText(label, w - pad().right - g.measureText(label).width, h - 2 * dpr);
      }
    }
    alphaAt(v) { return this.at(v, this.Y); }
  }

  class GradientOpacityEditor extends TFEditor {
    constructor(canvas, onChange) {
      super(canvas, onChange);
      this.Y = 1;
      this.max = 1;
      this.suffix = " /mm";
    }
    setMaximum(max) { this.max = max > 0 ? max : 1; this.draw(); }
    range() { return [0, this.max]; }
    marker() { return false; }    // every point has a handle
    newPoint(v, a) { return [v, a]; }
    colourAt() { return [0.85, 0.87, 0.9]; }
  }

  window.TFEditor = TFEditor;
  window.GradientOpacityEditor = GradientOpacityEditor;
})();
