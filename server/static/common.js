// What both pages (index.html, live.html) share, loaded before their own script: the bearer
// token of this tab, the calls to the service, the sign-in form and the status lines.
"use strict";

const $ = (sel) => document.querySelector(sel);
// the token lives as long as the tab (sessionStorage), not on disk for every later visitor
const auth = { token: sessionStorage.getItem("cpi-token") || "" };

// The page talks to its own origin only: the server's absolute links may name the same service
// by another host name (its --public-url or the address it listens on).
function here(href) {
  const u = new URL(href, location.href);
  return u.pathname + u.search;
}

function headers(extra) {
  const h = { ...(extra || {}) };
  if (auth.token) h.Authorization = `Bearer ${auth.token}`;
  return h;
}

async function api(path, opts = {}) {
  const r = await fetch(here(path), { ...opts, headers: headers(opts.headers) });
  if (!r.ok) {
    let detail = r.statusText;
    try { detail = (await r.json()).detail || detail; } catch (e) { /* not JSON */ }
    throw new Error(`${r.status}: ${detail}`);
  }
  return r;
}

function say(sel, text, error) {
  const el = $(sel);
  el.textContent = text;
  el.className = error ? "error" : "muted";
}

// The sign-in form's submit: keep the token typed in #token for this tab, then ``signedIn()``
// (the page's first calls, which say "signed in" when the token works); a failure shows in
// #whoami.
async function signInWith(ev, signedIn) {
  if (ev) ev.preventDefault();
  auth.token = $("#token").value.trim();
  sessionStorage.setItem("cpi-token", auth.token);
  try {
    await signedIn();
  } catch (e) {
    say("#whoami", `sign-in failed: ${e.message}`, true);
  }
}

// ---- units, numbers, images: what the job viewer and the live page draw with ----------------

// Length units: the canonical ids of cpi_cl.model.units (m, cm, mm, um, nm) or "unknown".
const LENGTH_SYMBOLS = { m: "m", cm: "cm", mm: "mm", um: "µm", "µm": "µm", nm: "nm" };

function lengthSymbol(unit) {
  return LENGTH_SYMBOLS[unit] || null;
}

// "189 mm", or "189 (unknown unit)" when the data do not say
function withUnit(value, unit) {
  const sym = lengthSymbol(unit);
  return sym ? `${value} ${sym}` : `${value} (unknown unit)`;
}

// a number for a label: 4 significant digits, exponent form for the very large or small
function fmtNum(v) {
  if (v === null || v === undefined || !Number.isFinite(v)) return "–";
  if (v === 0) return "0";
  const a = Math.abs(v);
  return a >= 1e5 || a < 1e-3 ? v.toExponential(2) : String(Number(v.toPrecision(4)));
}

// ``{data: Float32Array, shape}`` of a little-endian float32 .npy (what the service sends)
function parseNpy(buf) {
  const bytes = new Uint8Array(buf);
  if (bytes[0] !== 0x93 || String.fromCharCode(...bytes.slice(1, 6)) !== "NUMPY") {
    throw new Error("not an .npy array");
  }
  const major = bytes[6];
  const dv = new DataView(buf);
  const hlen = major === 1 ? dv.getUint16(8, true) : dv.getUint32(8, true);
  const start = major === 1 ? 10 : 12;
  const header = new TextDecoder().decode(bytes.slice(start, start + hlen));
  if (!/'descr':\s*'<f4'/.test(header) || /'fortran_order':\s*True/.test(header)) {
    throw new Error(`unsupported .npy header ${header}`);
  }
  const shape = /'shape':\s*\(([^)]*)\)/.exec(header)[1].split(",")
    .map((s) => s.trim()).filter((s) => s).map(Number);
  const offset = start + hlen;
  const n = shape.reduce((a, b) => a * b, 1);
  const data = new Float32Array(buf.slice(offset, offset + 4 * n));
  return { data, shape };
}

// Colour maps as RGB control points in 0..1, evenly spaced from the low to the high limit: the
// same table as cpi_cl.volumes.sections.COLORMAPS (the server draws the 3D frames with it).
const COLORMAPS = {
  gray: [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]],
  viridis: [[0.267, 0.005, 0.329], [0.283, 0.141, 0.458], [0.254, 0.265, 0.530],
    [0.207, 0.372, 0.553], [0.164, 0.471, 0.558], [0.128, 0.567, 0.551],
    [0.135, 0.659, 0.518], [0.267, 0.749, 0.441], [0.478, 0.821, 0.318],
    [0.741, 0.873, 0.150], [0.993, 0.906, 0.144]],
  magma: [[0.001, 0.000, 0.016], [0.078, 0.055, 0.212], [0.231, 0.059, 0.439],
    [0.392, 0.102, 0.502], [0.549, 0.161, 0.506], [0.718, 0.216, 0.475],
    [0.871, 0.286, 0.408], [0.969, 0.439, 0.361], [0.996, 0.624, 0.427],
    [0.996, 0.812, 0.573], [0.988, 0.992, 0.749]],
  inferno: [[0.001, 0.000, 0.016], [0.086, 0.043, 0.224], [0.259, 0.039, 0.408],
    [0.416, 0.090, 0.431], [0.576, 0.149, 0.404], [0.737, 0.216, 0.329],
    [0.867, 0.318, 0.227], [0.953, 0.471, 0.098], [0.988, 0.647, 0.039],
    [0.965, 0.843, 0.275], [0.988, 1.000, 0.643]],
};
const NAN_RGB = [40, 40, 40];

// Contrast shared by every image of a page: a colour map and the limits lo..hi, with the
// auto limits (0.5 and 99.5 percentiles), min/max, or the user's own.
const Contrast = {
  cmap: "gray", mode: "auto", lo: 0, hi: 1, luts: {},

  // 256 RGB entries of a map
  lut(name) {
    if (this.luts[name]) return this.luts[name];
    const pts = COLORMAPS[name] || COLORMAPS.gray;
    const out = new Uint8ClampedArray(256 * 3);
    for (let i = 0; i < 256; i++) {
      const pos = (i / 255) * (pts.length - 1);
      const k = Math.min(Math.floor(pos), pts.length - 2);
      const f = pos - k;
      for (let c = 0; c < 3; c++) out[3 * i + c] = Math.round((pts[k][c] * (1 - f) + pts[k + 1][c] * f) * 255);
    }
    this.luts[name] = out;
    return out;
  },

  // the LUT entry of one value (NaN: -1)
  index(v) {
    if (!Number.isFinite(v)) return -1;
    if (!(this.hi > this.lo)) return 128;
    const t = (v - this.lo) / (this.hi - this.lo);
    return t <= 0 ? 0 : t >= 1 ? 255 : Math.round(t * 255);
  },

  // ImageData (w x h) of values[row * w + col] on the current map and limits
  paint(values, w, h) {
    const img = new ImageData(w, h);
    const lut = this.lut(this.cmap);
    for (let p = 0; p < w * h; p++) {
      const i = this.index(values[p]);
      const o = 4 * p;
      if (i < 0) { img.data[o] = NAN_RGB[0]; img.data[o + 1] = NAN_RGB[1]; img.data[o + 2] = NAN_RGB[2]; }
      else { img.data[o] = lut[3 * i]; img.data[o + 1] = lut[3 * i + 1]; img.data[o + 2] = lut[3 * i + 2]; }
      img.data[o + 3] = 255;
    }
    return img;
  },

  // an offscreen canvas holding values[h, w] painted pixel for pixel
  canvasOf(values, w, h) {
    const c = document.createElement("canvas");
    c.width = w;
    c.height = h;
    c.getContext("2d").putImageData(this.paint(values, w, h), 0, 0);
    return c;
  },

  // the colour bar: the map from lo (left) to hi (right), ticks and the limits written
  drawBar(canvas, label) {
    const ctx = canvas.getContext("2d");
    const w = canvas.width, h = canvas.height, pad = 10, bar = 14;
    ctx.clearRect(0, 0, w, h);
    const lut = this.lut(this.cmap);
    for (let x = 0; x < w - 2 * pad; x++) {
      const i = Math.round((x / (w - 2 * pad - 1)) * 255);
      ctx.fillStyle = `rgb(${lut[3 * i]},${lut[3 * i + 1]},${lut[3 * i + 2]})`;
      ctx.fillRect(pad + x, 4, 1, bar);
    }
    ctx.strokeStyle = "#556";
    ctx.strokeRect(pad - 0.5, 3.5, w - 2 * pad + 1, bar + 1);
    ctx.fillStyle = "#1d232b";
    ctx.font = "11px system-ui, sans-serif";
    ctx.textBaseline = "top";
    for (const [frac, align] of [[0, "left"], [0.5, "center"], [1, "right"]]) {
      const x = pad + frac * (w - 2 * pad);
      ctx.fillRect(Math.round(x), bar + 4, 1, 4);
      ctx.textAlign = align;
      ctx.fillText(fmtNum(this.lo + frac * (this.hi - this.lo)), x, bar + 9);
    }
    if (label) { ctx.textAlign = "center"; ctx.fillText(label, w / 2, bar + 22); }
    canvas.dataset.lo = String(this.lo);
    canvas.dataset.hi = String(this.hi);
    canvas.dataset.cmap = this.cmap;
  },
};

// Percentile limits of the finite values of several arrays (every value counts the same;
// at most ~200k sampled evenly), with min and max: {lo, hi, min, max}.
function robustLimits(arrays, loPct = 0.5, hiPct = 99.5) {
  const total = arrays.reduce((n, a) => n + a.length, 0);
  const stride = Math.max(1, Math.ceil(total / 200000));
  const sample = [];
  let min = Infinity, max = -Infinity;
  for (const a of arrays) {
    for (let i = 0; i < a.length; i++) {
      const v = a[i];
      if (!Number.isFinite(v)) continue;
      if (v < min) min = v;
      if (v > max) max = v;
      if (i % stride === 0) sample.push(v);
    }
  }
  if (!sample.length) return { lo: 0, hi: 0, min: 0, max: 0 };
  sample.sort((a, b) => a - b);
  const at = (p) => {
    const r = (p / 100) * (sample.length - 1);
    const k = Math.floor(r);
    return k + 1 < sample.length ? sample[k] + (r - k) * (sample[k + 1] - sample[k]) : sample[k];
  };
  let lo = at(loPct), hi = at(hiPct);
  if (!(hi > lo)) { lo = min; hi = max; }
  return { lo, hi, min, max };
}

// About n round tick values (1-2-5 steps) between lo and hi
function niceTicks(lo, hi, n = 5) {
  if (!(hi > lo)) return [lo];
  const raw = (hi - lo) / n;
  const mag = 10 ** Math.floor(Math.log10(raw));
  // the 1-2-5 step nearest to the raw one (on a log scale)
  const step = [1, 2, 5, 10].map((m) => m * mag)
    .reduce((a, b) => (Math.abs(Math.log(b / raw)) < Math.abs(Math.log(a / raw)) ? b : a));
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) {
    out.push(Math.abs(v) < step * 1e-9 ? 0 : Number(v.toPrecision(12)));
  }
  return out;
}

// A 1-2-5 length close to ``target`` (for scale bars)
function niceLength(target) {
  const mag = 10 ** Math.floor(Math.log10(target));
  return [5, 2, 1].map((m) => m * mag).find((s) => s <= target) || mag;
}

// Sign in by itself when the server says it runs without auth (the landing page's ``auth``);
// ``signIn`` is the page's own sign-in. True when it did.
async function autoSignIn(signIn) {
  try {
    const r = await fetch(here("/?f=json"), { headers: { Accept: "application/json" } });
    if (r.ok && (await r.json()).auth === "none") {
      $("#token").value = "";
      await signIn();
      return true;
    }
  } catch (e) { /* the server is not up yet: the form stays */ }
  return false;
}
