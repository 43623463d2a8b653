// The job viewer of index.html (#viewer): the plane under the z slider with zoom, pan and the
// value under the cursor; the xz and yz sections through a clicked point in physical aspect
// (each plane drawn at its own z, so non-uniform z shows as it was refocused), with axes in the
// stack's unit; the value along z through that point, or along a line drawn with shift-drag;
// a 3D view, the maximum-intensity projection turned about y (PNG frames rendered by the
// server); one colour map and one pair of contrast limits for all of them (common.js Contrast).
//
// Everything comes from the job's view routes (/jobs/{id}/view...): one plane, section or frame
// per request, never the stack. Lengths are in the stack's unit; planes are indexed in
// ascending z (the slider's order); images are drawn with row 0 (the smallest y) at the top.
"use strict";

const Viewer = {
  job: null, doc: null, k: 0, planes: new Map(), point: null, sections: {}, line: null,
  view: null, drag: null, frames: new Map(), angle: 0, turning: null, ticket: 0,
  W: 480, H: 480,

  unitText() { return lengthSymbol(this.doc.unit) || "unknown unit"; },
  // a length to a thousandth of the stack's width (no rounding noise such as 2.7e-15)
  fmtLen(v) {
    const e = this.doc.extent.x;
    const digits = Math.max(0, Math.min(12, 3 - Math.floor(Math.log10(e[1] - e[0] || 1))));
    return fmtNum(Number(v.toFixed(digits)));
  },
  axisLabel(name) {
    const sym = lengthSymbol(this.doc.unit);
    return sym ? `${name} (${sym})` : `${name} (unknown unit)`;
  },
  zOf(k) { return this.doc.z_known ? this.doc.planes[k].z : k; },
  zText(k) {
    return this.doc.z_known ? withUnit(fmtNum(this.doc.planes[k].z), this.doc.unit) : `plane ${k}`;
  },

  // --- opening and closing -----------------------------------------------------------------
  async open(job, k) {
    this.close();
    this.job = job;
    const doc = await (await api(`/jobs/${job}/view`)).json();
    if (this.job !== job) return;
    this.doc = doc;
    const sel = $("#cmap");
    if (!sel.options.length) {
      for (const name of Object.keys(COLORMAPS)) sel.add(new Option(name, name));
    }
    sel.value = Contrast.cmap;
    this.setLimits($("#contrast-mode").value || "auto");
    const four = doc.dims === "zyx";
    $("#plane-panel").hidden = !four;
    $("#mip-panel").hidden = !doc.mip_angles.length;
    $("#sections-panel").hidden = false;
    $("#yz-view").hidden = !four;
    $("#preview-panel").hidden = !four;  // a 2D Gamma's planes are lines: no plane previews
    $("#point-label").textContent = four ? "" : "every plane (a 2D Γ: each plane is a line in x)";
    $("#mip-angle").max = String(Math.max(doc.mip_angles.length - 1, 0));
    $("#mip-angle").value = "0";
    $("#viewer").dataset.unit = doc.unit;
    this.fit();
    if (four) {
      await this.setPlane(k || 0);
      const e = doc.extent;
      // the centre, unless a click chose a point while the plane loaded
      if (!this.point) await this.select((e.x[0] + e.x[1]) / 2, (e.y[0] + e.y[1]) / 2, false);
      if (doc.mip_angles.length) await this.showFrame(0);
    } else {
      this.k = k || 0;
      this.point = { x: (doc.extent.x[0] + doc.extent.x[1]) / 2, y: null };
      await this.loadSections();
    }
    if (this.job === job) $("#viewer").dataset.ready = job;
  },

  close() {
    delete $("#viewer").dataset.ready;
    this.stopTurning();
    this.job = null;
    this.doc = null;
    this.planes.clear();
    this.frames.clear();
    this.sections = {};
    this.point = null;
    this.line = null;
  },

  // --- contrast and colour map, shared by every view -----------------------------------------
  setLimits(mode) {
    const lim = this.doc ? this.doc.limits : { lo: 0, hi: 1, min: 0, max: 1 };
    Contrast.mode = mode;
    if (mode === "auto") { Contrast.lo = lim.lo; Contrast.hi = lim.hi; }
    else if (mode === "minmax") { Contrast.lo = lim.min; Contrast.hi = lim.max; }
    else {
      const lo = parseFloat($("#clim-lo").value), hi = parseFloat($("#clim-hi").value);
      if (Number.isFinite(lo) && Number.isFinite(hi) && hi > lo) { Contrast.lo = lo; Contrast.hi = hi; }
    }
    $("#contrast-mode").value = mode;
    if (mode !== "manual") {
      $("#clim-lo").value = String(Number(Contrast.lo.toPrecision(6)));
      $("#clim-hi").value = String(Number(Contrast.hi.toPrecision(6)));
    }
    this.repaint();
  },

  repaint() {
    Contrast.drawBar($("#colorbar"), "value (every plane, section and 3D frame)");
    if (!this.doc) return;
    for (const p of this.planes.values()) { p.canvas = null; if (p.detail) p.detail.canvas = null; }
    this.drawPlane();
    for (const axis of Object.keys(this.sections)) this.drawSection(axis);
    if (this.doc.mip_angles.length) {
      clearTimeout(this.frameTimer);
      this.frameTimer = setTimeout(() => this.showFrame(this.angle).catch(() => {}), 150);
    }
  },

  // --- the plane -----------------------------------------------------------------------------
  async fetchArray(href) {
    const r = await api(href);
    const arr = parseNpy(await r.arrayBuffer());
    const axis = (name) => {
      const v = (r.headers.get(name) || "").split(" ").map(Number);
      return v.length === 3 ? { first: v[0], step: v[1], n: v[2] } : null;
    };
    return { ...arr, ax: axis("X-Axis-X"), ay: axis("X-Axis-Y"), au: axis("X-Axis-U"),
             step: parseInt(r.headers.get("X-Step") || "1", 10) };
  },

  async plane(k) {
    let p = this.planes.get(k);
    if (!p) {
      const a = await this.fetchArray(`/jobs/${this.job}/view/planes/${k}`);
      p = { k, values: a.data, ny: a.shape[0], nx: a.shape[1], ax: a.ax, ay: a.ay, step: a.step };
      this.planes.set(k, p);
      if (this.planes.size > 24) this.planes.delete(this.planes.keys().next().value);
    }
    return p;
  },

  async setPlane(k) {
    if (!this.doc) return;
    this.k = k;
    const ticket = ++this.ticket;
    const p = await this.plane(k);
    if (ticket !== this.ticket || !this.doc) return;
    const c = $("#plane-view");
    c.dataset.index = String(k);
    c.dataset.z = String(this.zOf(k));
    this.drawPlane();
    for (const axis of Object.keys(this.sections)) this.drawSection(axis);
    if (this.line) this.drawLineProfile();
    this.refine(p);
  },

  fit() {
    const e = this.doc.extent;
    if (!e.y) return;
    const s = 0.96 * Math.min(this.W / (e.x[1] - e.x[0]), this.H / (e.y[1] - e.y[0]));
    this.view = { cx: (e.x[0] + e.x[1]) / 2, cy: (e.y[0] + e.y[1]) / 2, s };
  },

  toScreen(x, y) {
    return [(x - this.view.cx) * this.view.s + this.W / 2, (y - this.view.cy) * this.view.s + this.H / 2];
  },
  toWorld(sx, sy) {
    return [(sx - this.W / 2) / this.view.s + this.view.cx, (sy - this.H / 2) / this.view.s + this.view.cy];
  },

  // page coordinates of the physical point (x, y) on the plane view (for scripts and tests)
  screenOf(x, y) {
    const r = $("#plane-view").getBoundingClientRect();
    const [sx, sy] = this.toScreen(x, y);
    return { x: r.left + (sx * r.width) / this.W, y: r.top + (sy * r.height) / this.H };
  },

  eventPoint(ev, canvas) {
    const r = canvas.getBoundingClientRect();
    return [((ev.clientX - r.left) * canvas.width) / r.width, ((ev.clientY - r.top) * canvas.height) / r.height];
  },

  paintedOf(p) {
    if (!p.canvas) p.canvas = Contrast.canvasOf(p.values, p.nx, p.ny);
    return p.canvas;
  },

  drawImageOf(ctx, p) {
    const [x0, y0] = this.toScreen(p.ax.first - p.ax.step / 2, p.ay.first - p.ay.step / 2);
    ctx.drawImage(this.paintedOf(p), x0, y0, p.nx * p.ax.step * this.view.s, p.ny * p.ay.step * this.view.s);
  },

  drawPlane() {
    const c = $("#plane-view");
    const ctx = c.getContext("2d");
    ctx.fillStyle = "#111";
    ctx.fillRect(0, 0, c.width, c.height);
    const p = this.planes.get(this.k);
    if (!p || !this.view) return;
    ctx.imageSmoothingEnabled = false;
    this.drawImageOf(ctx, p);
    if (p.detail) this.drawImageOf(ctx, p.detail);
    ctx.lineWidth = 1;
    if (this.point && this.point.y !== null) {
      const [sx, sy] = this.toScreen(this.point.x, this.point.y);
      ctx.strokeStyle = "rgba(255, 80, 80, 0.9)";
      ctx.beginPath();
      ctx.moveTo(sx, 0); ctx.lineTo(sx, c.height);
      ctx.moveTo(0, sy); ctx.lineTo(c.width, sy);
      ctx.stroke();
    }
    if (this.line) {
      const [ax, ay] = this.toScreen(this.line.a[0], this.line.a[1]);
      const [bx, by] = this.toScreen(this.line.b[0], this.line.b[1]);
      ctx.strokeStyle = "#ffd400";
      ctx.lineWidth = 2;
      ctx.beginPath(); ctx.moveTo(ax, ay); ctx.lineTo(bx, by); ctx.stroke();
    }
    this.scaleBar(ctx, this.view.s, 12, c.height - 14, c.width / 5);
    ctx.fillStyle = "#fff";
    ctx.font = "13px system-ui, sans-serif";
    ctx.textAlign = "left";
    ctx.textBaseline = "top";
    ctx.fillText(this.doc.z_known ? `z = ${this.zText(this.k)}` : this.zText(this.k), 8, 8);
  },

  // a scale bar of a 1-2-5 length near ``target`` pixels; ``s`` pixels per unit
  scaleBar(ctx, s, x, y, target) {
    const len = niceLength(target / s);
    const px = len * s;
    ctx.fillStyle = "#fff";
    ctx.strokeStyle = "#000";
    ctx.lineWidth = 3;
    ctx.strokeRect(x, y, px, 4);
    ctx.fillRect(x, y, px, 4);
    ctx.font = "12px system-ui, sans-serif";
    ctx.textAlign = "left";
    ctx.textBaseline = "bottom";
    ctx.lineWidth = 3;
    const text = withUnit(fmtNum(len), this.doc.unit);
    ctx.strokeText(text, x, y - 2);
    ctx.fillText(text, x, y - 2);
  },

  // the value of the pixel holding (x, y) in plane data p (its detail window first)
  sample(p, x, y) {
    for (const d of p.detail ? [p.detail, p] : [p]) {
      const j = Math.round((x - d.ax.first) / d.ax.step), i = Math.round((y - d.ay.first) / d.ay.step);
      if (i >= 0 && i < d.ny && j >= 0 && j < d.nx) return { v: d.values[i * d.nx + j], step: d.step };
    }
    return null;
  },

  // bilinear between the pixel centres of p (NaN outside its field of view)
  bilinear(p, x, y) {
    const fx = (x - p.ax.first) / p.ax.step, fy = (y - p.ay.first) / p.ay.step;
    if (fx < -0.5 || fy < -0.5 || fx > p.nx - 0.5 || fy > p.ny - 0.5) return NaN;
    const cx = Math.min(Math.max(fx, 0), p.nx - 1), cy = Math.min(Math.max(fy, 0), p.ny - 1);
    const j = Math.min(Math.floor(cx), Math.max(p.nx - 2, 0)), i = Math.min(Math.floor(cy), Math.max(p.ny - 2, 0));
    const tx = p.nx > 1 ? cx - j : 0, ty = p.ny > 1 ? cy - i : 0;
    const at = (ii, jj) => p.values[Math.min(ii, p.ny - 1) * p.nx + Math.min(jj, p.nx - 1)];
    return (at(i, j) * (1 - tx) + at(i, j + 1) * tx) * (1 - ty) + (at(i + 1, j) * (1 - tx) + at(i + 1, j + 1) * tx) * ty;
  },

  readout(sx, sy) {
    const p = this.planes.get(this.k);
    if (!p) return;
    const [x, y] = this.toWorld(sx, sy);
    const u = this.doc.unit;
    const where = `x = ${withUnit(this.fmtLen(x), u)}, y = ${withUnit(this.fmtLen(y), u)}, z = ${this.zText(this.k)}`;
    const s = this.sample(p, x, y);
    const el = $("#cursor");
    el.textContent = s === null ? `${where}: outside this plane's field of view`
      : `${where}: value ${fmtNum(s.v)}${s.step > 1 ? ` (mean of ${s.step}×${s.step} pixels)` : ""}`;
    el.dataset.value = s === null ? "" : String(s.v);
  },

  // a larger plane than the page gets at once is fetched again, at full resolution, for the
  // window in view once the view has been zoomed in enough to need it
  refine(p) {
    clearTimeout(this.refineTimer);
    if (!p || p.step <= 1) return;
    this.refineTimer = setTimeout(async () => {
      const fine = p.ax.step / p.step;
      if (this.view.s * fine * p.step < 2) { p.detail = null; return; }
      const [x0, y0] = this.toWorld(0, 0), [x1, y1] = this.toWorld(this.W, this.H);
      const first = (a) => a.first - (a.step * (p.step - 1)) / (2 * p.step);
      const nfull = (a, n) => n * p.step;
      const clampRange = (lo, hi, a, n) => {
        const f = first(a), d = a.step / p.step;
        return [Math.max(0, Math.floor((lo - f) / d)), Math.min(nfull(a, n), Math.ceil((hi - f) / d) + 1)];
      };
      const [c0, c1] = clampRange(x0, x1, p.ax, p.nx), [r0, r1] = clampRange(y0, y1, p.ay, p.ny);
      if (c1 <= c0 || r1 <= r0) return;
      const full = this.doc.planes[p.k];
      const cols = [c0, Math.min(c1, full.x.n)], rows = [r0, Math.min(r1, full.y.n)];
      const step = Math.max(1, Math.ceil(Math.max(cols[1] - cols[0], rows[1] - rows[0]) / this.doc.max_side));
      if (step >= p.step) return;
      const a = await this.fetchArray(`/jobs/${this.job}/view/planes/${p.k}?step=${step}` +
        `&rows=${rows[0]}:${rows[1]}&cols=${cols[0]}:${cols[1]}`);
      p.detail = { values: a.data, ny: a.shape[0], nx: a.shape[1], ax: a.ax, ay: a.ay, step: a.step };
      if (this.k === p.k) this.drawPlane();
    }, 250);
  },

  zoom(sx, sy, factor) {
    const [x, y] = this.toWorld(sx, sy);
    const e = this.doc.extent;
    const fit = Math.min(this.W / (e.x[1] - e.x[0]), this.H / (e.y[1] - e.y[0]));
    this.view.s = Math.min(Math.max(this.view.s * factor, fit / 8), fit * 256);
    this.view.cx = x - (sx - this.W / 2) / this.view.s;
    this.view.cy = y - (sy - this.H / 2) / this.view.s;
    this.drawPlane();
    this.refine(this.planes.get(this.k));
  },

  // --- the point: sections through it --------------------------------------------------------
  async select(x, y, draw = true) {
    const e = this.doc.extent;
    if (x < e.x[0] || x > e.x[1] || y < e.y[0] || y > e.y[1]) {
      say("#section-cursor", "that point is outside every plane: click on the image", true);
      return;
    }
    this.point = { x, y };
    $("#point-label").textContent = `(x, y) = (${this.fmtLen(x)}, ${this.fmtLen(y)}) ${this.unitText()}`;
    if (draw) this.drawPlane();
    try {
      await this.loadSections();
    } catch (err) {
      say("#section-cursor", `no sections: ${err.message}`, true);
    }
  },

  async loadSections() {
    const { x, y } = this.point;
    const job = this.job;
    const base = `/jobs/${job}/view/section`;
    const asks = [["xz", this.doc.dims === "zyx" ? `${base}?axis=xz&y=${y}` : `${base}?axis=xz`]];
    if (this.doc.dims === "zyx") asks.push(["yz", `${base}?axis=yz&x=${x}`]);
    const got = await Promise.all(asks.map(async ([axis, href]) => [axis, await this.fetchArray(href)]));
    if (this.job !== job) return;
    for (const [axis, a] of got) {
      this.sections[axis] = { values: a.data, nz: a.shape[0], nu: a.shape[1], u: a.au,
                              at: axis === "xz" ? y : x };
      this.drawSection(axis);
    }
    this.drawZProfile();
    $("#sections-panel").dataset.x = String(x);
    $("#sections-panel").dataset.y = String(y);
  },

  // the z of each plane's band: from halfway to the plane before to halfway to the next
  bandEdges() {
    const n = this.doc.planes.length;
    const z = this.doc.planes.map((_, k) => this.zOf(k));
    const edges = new Array(n + 1);
    const gap = n > 1 ? null : (this.doc.extent.x[1] - this.doc.extent.x[0]) / 20;
    for (let k = 1; k < n; k++) edges[k] = (z[k - 1] + z[k]) / 2;
    edges[0] = z[0] - (gap || (z[1] - z[0]) / 2);
    edges[n] = z[n - 1] + (gap || (z[n - 1] - z[n - 2]) / 2);
    return edges;
  },

  drawSection(axis) {
    const sec = this.sections[axis];
    if (!sec || !this.doc) return;
    const c = $(`#${axis}-view`);
    const ctx = c.getContext("2d");
    const edges = this.bandEdges();
    const u0 = sec.u.first - sec.u.step / 2, uw = Math.max(sec.u.n * sec.u.step, 1e-300);
    const zh = edges[edges.length - 1] - edges[0];
    // physical aspect: one scale for u and z (planes without z: bands of equal height instead)
    const maxW = 420, maxH = 420;
    let su = Math.min(maxW / uw, this.doc.z_known ? maxH / zh : Infinity);
    let sz = this.doc.z_known ? su : Math.min(maxH, 14 * sec.nz) / zh;
    if (!Number.isFinite(su)) su = maxW / uw;
    const pw = Math.max(4, Math.round(uw * su)), ph = Math.max(4, Math.round(zh * sz));
    const m = { l: 62, r: 14, t: 10, b: 40 };
    c.width = pw + m.l + m.r;
    c.height = ph + m.t + m.b;
    ctx.fillStyle = "#fff";
    ctx.fillRect(0, 0, c.width, c.height);
    const rowPlane = new Int32Array(ph);
    for (let py = 0, k = 0; py < ph; py++) {
      const z = edges[0] + (py + 0.5) / sz;
      while (k < sec.nz - 1 && z > edges[k + 1]) k++;
      rowPlane[py] = k;
    }
    const values = new Float32Array(pw * ph);
    for (let py = 0; py < ph; py++) {
      const row = rowPlane[py] * sec.nu;
      for (let px = 0; px < pw; px++) {
        const j = Math.min(sec.nu - 1, Math.floor(((px + 0.5) / su) / sec.u.step));
        values[py * pw + px] = sec.values[row + j];
      }
    }
    ctx.putImageData(Contrast.paint(values, pw, ph), m.l, m.t);
    const X = (u) => m.l + (u - u0) * su, Y = (z) => m.t + (z - edges[0]) * sz;
    // the point and the plane on show
    ctx.strokeStyle = "rgba(255, 80, 80, 0.9)";
    ctx.lineWidth = 1;
    const at = axis === "xz" ? this.point.x : this.point.y;
    ctx.beginPath();
    if (at !== null && at !== undefined) { ctx.moveTo(X(at), m.t); ctx.lineTo(X(at), m.t + ph); }
    ctx.moveTo(m.l, Y(this.zOf(this.k))); ctx.lineTo(m.l + pw, Y(this.zOf(this.k)));
    ctx.stroke();
    // axes in the stack's unit; a mark at every plane's z on the right edge
    ctx.strokeStyle = "#1d232b";
    ctx.fillStyle = "#1d232b";
    ctx.strokeRect(m.l - 0.5, m.t - 0.5, pw + 1, ph + 1);
    ctx.font = "11px system-ui, sans-serif";
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    for (const t of niceTicks(u0, u0 + uw, Math.max(3, Math.round(pw / 60)))) {
      ctx.fillRect(Math.round(X(t)), m.t + ph, 1, 4);
      ctx.fillText(fmtNum(t), X(t), m.t + ph + 6);
    }
    ctx.fillText(this.axisLabel(axis === "xz" ? "x" : "y"), m.l + pw / 2, m.t + ph + 22);
    ctx.textAlign = "right";
    ctx.textBaseline = "middle";
    const zt = this.doc.z_known ? niceTicks(edges[0], edges[edges.length - 1], Math.max(3, Math.round(ph / 40)))
      : this.doc.planes.map((_, k) => k).filter((k) => k % Math.ceil(sec.nz / 8) === 0);
    for (const t of zt) {
      ctx.fillRect(m.l - 4, Math.round(Y(t)), 4, 1);
      ctx.fillText(fmtNum(t), m.l - 6, Y(t));
    }
    if (sec.nz <= 400) {
      for (let k = 0; k < sec.nz; k++) ctx.fillRect(m.l + pw + 2, Math.round(Y(this.zOf(k))), 5, 1);
    }
    ctx.save();
    ctx.translate(12, m.t + ph / 2);
    ctx.rotate(-Math.PI / 2);
    ctx.textAlign = "center";
    ctx.fillText(this.doc.z_known ? this.axisLabel("z") : "plane", 0, 0);
    ctx.restore();
    sec.map = { m, pw, ph, su, sz, u0, edges, rowPlane };
    c.dataset.at = String(sec.at);
    c.dataset.planes = String(sec.nz);
  },

  sectionPoint(axis, ev) {
    const sec = this.sections[axis];
    if (!sec || !sec.map) return null;
    const { m, pw, ph, su, u0, rowPlane } = sec.map;
    const [sx, sy] = this.eventPoint(ev, $(`#${axis}-view`));
    const px = Math.floor(sx - m.l), py = Math.floor(sy - m.t);
    if (px < 0 || py < 0 || px >= pw || py >= ph) return null;
    const u = u0 + (px + 0.5) / su;
    const k = rowPlane[py];
    const j = Math.min(sec.nu - 1, Math.floor((u - u0) / sec.u.step));
    return { u, k, v: sec.values[k * sec.nu + j] };
  },

  // the values along z through the point: the column of the xz section at its x
  drawZProfile() {
    const sec = this.sections.xz;
    if (!sec) return;
    const j = Math.min(sec.nu - 1, Math.max(0, Math.round((this.point.x - sec.u.first) / sec.u.step)));
    const z = [], v = [];
    for (let k = 0; k < sec.nz; k++) { z.push(this.zOf(k)); v.push(sec.values[k * sec.nu + j]); }
    let best = -1;
    v.forEach((val, k) => { if (Number.isFinite(val) && (best < 0 || val > v[best])) best = k; });
    const c = $("#profile");
    c.dataset.kind = "z";
    c.dataset.peakZ = best < 0 ? "" : String(z[best]);
    const where = this.doc.dims === "zyx"
      ? `(x, y) = (${this.fmtLen(this.point.x)}, ${this.fmtLen(this.point.y)}) ${this.unitText()}`
      : `x = ${withUnit(this.fmtLen(this.point.x), this.doc.unit)}`;
    $("#profile-title").textContent = `value along z at ${where}` +
      (best < 0 ? ": outside every plane" : `: brightest at z = ${this.zText(best)}`);
    this.plot(c, z, v, this.doc.z_known ? this.axisLabel("z") : "plane", best);
  },

  drawLineProfile() {
    const p = this.planes.get(this.k);
    if (!p || !this.line) return;
    const [ax, ay] = this.line.a, [bx, by] = this.line.b;
    const len = Math.hypot(bx - ax, by - ay);
    const n = 256, d = [], v = [];
    for (let i = 0; i < n; i++) {
      const t = i / (n - 1);
      d.push(t * len);
      v.push(this.bilinear(p, ax + t * (bx - ax), ay + t * (by - ay)));
    }
    const c = $("#profile");
    c.dataset.kind = "line";
    c.dataset.length = String(len);
    $("#profile-title").textContent = `line profile on the plane at z = ${this.zText(this.k)}, ` +
      `length ${withUnit(fmtNum(len), this.doc.unit)}`;
    this.plot(c, d, v, this.axisLabel("distance along the line"), -1);
  },

  // a line plot of v against t on the canvas c (the current contrast limits marked)
  plot(c, t, v, xLabel, mark) {
    const ctx = c.getContext("2d");
    const m = { l: 56, r: 12, t: 10, b: 40 };
    const pw = c.width - m.l - m.r, ph = c.height - m.t - m.b;
    ctx.fillStyle = "#fff";
    ctx.fillRect(0, 0, c.width, c.height);
    const fin = v.filter(Number.isFinite);
    if (!fin.length || t.length < 1) return;
    let lo = Math.min(...fin), hi = Math.max(...fin);
    if (!(hi > lo)) { lo -= 0.5; hi += 0.5; }
    const t0 = t[0], t1 = t.length > 1 ? t[t.length - 1] : t[0] + 1;
    const X = (x) => m.l + ((x - t0) / (t1 - t0 || 1)) * pw, Y = (y) => m.t + ph - ((y - lo) / (hi - lo)) * ph;
    ctx.strokeStyle = "#1d232b";
    ctx.strokeRect(m.l - 0.5, m.t - 0.5, pw + 1, ph + 1);
    ctx.fillStyle = "#1d232b";
    ctx.font = "11px system-ui, sans-serif";
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    for (const x of niceTicks(Math.min(t0, t1), Math.max(t0, t1), 5)) {
      ctx.fillRect(Math.round(X(x)), m.t + ph, 1, 4);
      ctx.fillText(fmtNum(x), X(x), m.t + ph + 6);
    }
    ctx.fillText(xLabel, m.l + pw / 2, m.t + ph + 22);
    ctx.textAlign = "right";
    ctx.textBaseline = "middle";
    for (const y of niceTicks(lo, hi, 4)) {
      ctx.fillRect(m.l - 4, Math.round(Y(y)), 4, 1);
      ctx.fillText(fmtNum(y), m.l - 6, Y(y));
    }
    ctx.strokeStyle = "#1f5fbf";
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    let pen = false;
    t.forEach((x, i) => {
      if (!Number.isFinite(v[i])) { pen = false; return; }
      if (pen) ctx.lineTo(X(x), Y(v[i])); else ctx.moveTo(X(x), Y(v[i]));
      pen = true;
    });
    ctx.stroke();
    if (t.length <= 64) {
      ctx.fillStyle = "#1f5fbf";
      t.forEach((x, i) => { if (Number.isFinite(v[i])) ctx.fillRect(X(x) - 2, Y(v[i]) - 2, 4, 4); });
    }
    if (mark >= 0) {
      ctx.strokeStyle = "#d62828";
      ctx.beginPath();
      ctx.arc(X(t[mark]), Y(v[mark]), 5, 0, 2 * Math.PI);
      ctx.stroke();
    }
  },

  // --- the 3D view: maximum-intensity projections turned about y -----------------------------
  async frame(i) {
    const angle = this.doc.mip_angles[i];
    const key = `${Contrast.cmap}|${Contrast.lo}|${Contrast.hi}|${angle}`;
    let f = this.frames.get(key);
    if (!f) {
      const q = new URLSearchParams({ angle: String(angle), cmap: Contrast.cmap,
                                      lo: String(Contrast.lo), hi: String(Contrast.hi) });
      const r = await api(`/jobs/${this.job}/view/projection?${q}`);
      const axis = (name) => (r.headers.get(name) || "").split(" ").map(Number);
      const bitmap = await createImageBitmap(await r.blob());
      const [, step] = axis("X-Axis-U");
      f = { bitmap, step, angle, key };
      if (this.frames.size >= 2 * this.doc.mip_angles.length) {
        const old = this.frames.keys().next().value;
        this.frames.get(old).bitmap.close();
        this.frames.delete(old);
      }
      this.frames.set(key, f);
    }
    return f;
  },

  async showFrame(i) {
    if (!this.doc || !this.doc.mip_angles.length) return;
    this.angle = i;
    const ticket = (this.frameTicket = (this.frameTicket || 0) + 1);
    const job = this.job;
    const f = await this.frame(i);
    if (ticket !== this.frameTicket || job !== this.job) return;
    const c = $("#mip-view");
    const sc = Math.min(440 / f.bitmap.width, 360 / f.bitmap.height);
    const w = Math.round(f.bitmap.width * sc), h = Math.round(f.bitmap.height * sc);
    if (c.width !== w || c.height !== h + 30) { c.width = w; c.height = h + 30; }
    const ctx = c.getContext("2d");
    ctx.fillStyle = "#111";
    ctx.fillRect(0, 0, c.width, c.height);
    ctx.imageSmoothingEnabled = true;
    ctx.drawImage(f.bitmap, 0, 0, w, h);
    this.scaleBar(ctx, sc / f.step, 10, h + 22, w / 5);
    this.compass(ctx, w - 74, 8, 66, f.angle);
    $("#mip-label").textContent = `turned ${f.angle}° about y (0°: looking along z)`;
    c.dataset.angle = String(f.angle);
    c.dataset.frames = String(this.frames.size);
    $("#mip-angle").value = String(i);
  },

  // a view from above (x to the right, z down): the volume's x-z box and the rays' direction
  compass(ctx, x, y, size, angle) {
    const e = this.doc.extent;
    const wx = e.x[1] - e.x[0], wz = e.z[1] - e.z[0];
    const s = (0.62 * size) / Math.max(wx, wz, 1e-300);
    const cx = x + size / 2, cy = y + size / 2;
    ctx.fillStyle = "rgba(255, 255, 255, 0.85)";
    ctx.fillRect(x, y, size, size);
    ctx.strokeStyle = "#1d232b";
    ctx.lineWidth = 1;
    ctx.strokeRect(cx - (wx * s) / 2, cy - (wz * s) / 2, wx * s, wz * s);
    const th = (angle * Math.PI) / 180;
    const dx = -Math.sin(th), dz = Math.cos(th);  // a ray's direction in (x, z)
    const r = size * 0.45;
    ctx.strokeStyle = "#d62828";
    ctx.lineWidth = 2;
    ctx.beginPath();
    ctx.moveTo(cx - dx * r, cy - dz * r);
    ctx.lineTo(cx + dx * r * 0.6, cy + dz * r * 0.6);
    ctx.stroke();
    ctx.fillStyle = "#d62828";
    ctx.beginPath();
    ctx.arc(cx - dx * r, cy - dz * r, 3, 0, 2 * Math.PI);
    ctx.fill();
    ctx.fillStyle = "#1d232b";
    ctx.font = "10px system-ui, sans-serif";
    ctx.textAlign = "left";
    ctx.textBaseline = "bottom";
    ctx.fillText("x→ z↓", x + 2, y + size - 1);
  },

  turn() {
    if (this.turning) { this.stopTurning(); return; }
    $("#mip-play").textContent = "stop";
    let busy = false;
    this.turning = setInterval(async () => {
      if (busy || !this.doc) return;
      busy = true;
      try { await this.showFrame((this.angle + 1) % this.doc.mip_angles.length); }
      catch (e) { this.stopTurning(); }
      busy = false;
    }, 250);
  },

  stopTurning() {
    if (this.turning) clearInterval(this.turning);
    this.turning = null;
    const b = $("#mip-play");
    if (b) b.textContent = "turn";
  },
};

// --- mouse and controls ----------------------------------------------------------------------
(function wire() {
  const c = $("#plane-view");
  c.addEventListener("pointerdown", (ev) => {
    if (!Viewer.doc) return;
    const [sx, sy] = Viewer.eventPoint(ev, c);
    Viewer.drag = { sx, sy, x: sx, y: sy, line: ev.shiftKey, moved: false, view: { ...Viewer.view } };
    if (ev.shiftKey) Viewer.line = { a: Viewer.toWorld(sx, sy), b: Viewer.toWorld(sx, sy) };
    c.setPointerCapture(ev.pointerId);
  });
  c.addEventListener("pointermove", (ev) => {
    if (!Viewer.doc || !Viewer.view) return;
    const [sx, sy] = Viewer.eventPoint(ev, c);
    const d = Viewer.drag;
    if (d) {
      if (Math.hypot(sx - d.sx, sy - d.sy) > 3) d.moved = true;
      if (d.line) {
        Viewer.line.b = Viewer.toWorld(sx, sy);
      } else if (d.moved) {
        Viewer.view.cx = d.view.cx - (sx - d.sx) / Viewer.view.s;
        Viewer.view.cy = d.view.cy - (sy - d.sy) / Viewer.view.s;
      }
      Viewer.drawPlane();
    }
    Viewer.readout(sx, sy);
  });
  c.addEventListener("pointerup", (ev) => {
    const d = Viewer.drag;
    Viewer.drag = null;
    if (!d || !Viewer.doc) return;
    const [sx, sy] = Viewer.eventPoint(ev, c);
    if (d.line) {
      if (d.moved) Viewer.drawLineProfile(); else Viewer.line = null;
      Viewer.drawPlane();
    } else if (!d.moved) {
      const [x, y] = Viewer.toWorld(sx, sy);
      Viewer.select(x, y);
    } else {
      Viewer.refine(Viewer.planes.get(Viewer.k));
    }
  });
  c.addEventListener("wheel", (ev) => {
    if (!Viewer.doc) return;
    ev.preventDefault();
    const [sx, sy] = Viewer.eventPoint(ev, c);
    Viewer.zoom(sx, sy, ev.deltaY < 0 ? 1.25 : 0.8);
  }, { passive: false });
  c.addEventListener("dblclick", () => {
    if (!Viewer.doc) return;
    Viewer.fit();
    Viewer.drawPlane();
  });
  c.addEventListener("pointerleave", () => { $("#cursor").textContent = ""; });
  $("#view-fit").addEventListener("click", () => { if (Viewer.doc) { Viewer.fit(); Viewer.drawPlane(); } });
  $("#view-zoom-in").addEventListener("click", () => { if (Viewer.doc) Viewer.zoom(Viewer.W / 2, Viewer.H / 2, 1.5); });
  $("#view-zoom-out").addEventListener("click", () => { if (Viewer.doc) Viewer.zoom(Viewer.W / 2, Viewer.H / 2, 1 / 1.5); });
  for (const axis of ["xz", "yz"]) {
    const s = $(`#${axis}-view`);
    s.addEventListener("pointermove", (ev) => {
      const hit = Viewer.sectionPoint(axis, ev);
      $("#section-cursor").className = "readout muted";
      if (!hit) { $("#section-cursor").textContent = ""; return; }
      const u = Viewer.doc.unit;
      $("#section-cursor").textContent = `${axis === "xz" ? "x" : "y"} = ${withUnit(Viewer.fmtLen(hit.u), u)}, ` +
        `z = ${Viewer.zText(hit.k)} (plane ${hit.k}): value ${fmtNum(hit.v)}`;
    });
    // a click on a section shows that plane, with the point moved to where it was clicked
    s.addEventListener("click", (ev) => {
      const hit = Viewer.sectionPoint(axis, ev);
      if (!hit || !Viewer.point) return;
      const slider = $("#zslider");
      slider.value = String(hit.k);
      slider.dispatchEvent(new Event("input"));
      if (Viewer.doc.dims === "zyx") {
        Viewer.select(axis === "xz" ? hit.u : Viewer.point.x, axis === "yz" ? hit.u : Viewer.point.y);
      }
    });
  }
  $("#cmap").addEventListener("change", () => { Contrast.cmap = $("#cmap").value; Viewer.repaint(); });
  $("#contrast-mode").addEventListener("change", () => Viewer.setLimits($("#contrast-mode").value));
  for (const id of ["#clim-lo", "#clim-hi"]) {
    $(id).addEventListener("change", () => Viewer.setLimits("manual"));
  }
  $("#mip-angle").addEventListener("input", () => {
    Viewer.showFrame(parseInt($("#mip-angle").value, 10)).catch((err) => {
      $("#mip-label").textContent = `no frame: ${err.message}`;
    });
  });
  $("#mip-play").addEventListener("click", () => Viewer.turn());
  Contrast.drawBar($("#colorbar"), "value");
})();
