// The live acquisition page: sign in, pick an acquisition (#live=ID), follow its event stream
// (GET /live/{id}/events, read with fetch so that the bearer token goes in a header, not in the
// URL), show every refreshed preview: the planes, the per-plane noise, the depth map.
"use strict";

const state = { id: null, abort: null, urls: [], seq: 0, finished: false, unit: "unknown",
                tiles: [], limits: null };

function fmt(v) {
  if (v === null || v === undefined) return "–";
  return Math.abs(v) >= 1e4 || (Math.abs(v) < 1e-3 && v !== 0) ? v.toExponential(3) : v.toPrecision(4);
}

async function signIn(ev) {
  await signInWith(ev, async () => {
    const list = (await (await api("/live")).json()).live;
    say("#whoami", "signed in");
    const sel = $("#live-id");
    sel.textContent = "";
    const wanted = new URLSearchParams(location.hash.slice(1)).get("live");
    const ids = list.map((a) => a.id);
    if (wanted && !ids.includes(wanted)) ids.unshift(wanted);
    for (const id of ids) {
      const a = list.find((x) => x.id === id);
      const o = document.createElement("option");
      o.value = id;
      o.textContent = a ? `${id.slice(0, 8)}… ${a.state}, ${a.frames} frames` : id;
      sel.appendChild(o);
    }
    if (wanted) { sel.value = wanted; watch(); }
  });
}

function showState(doc) {
  $("#status-section").hidden = false;
  state.unit = doc.unit || "unknown";
  $("#depth-unit").textContent = `(z of best focus, ${lengthSymbol(state.unit) || "unknown unit"})`;
  $("#live-state").textContent = doc.state + (doc.expires ? ` (expires ${doc.expires} UTC unless frames come)` : "");
  $("#live-state").dataset.state = doc.state;
  $("#live-frames").textContent = String(doc.frames);
  $("#live-frames").dataset.frames = String(doc.frames);
  // what the frames are and when previews come (every N frames, and every N s if asked)
  const sensors = doc.single_sensor
    ? `one ${doc.shape_a.join("×")} sensor, two ROIs`
    : `${doc.shape_a.join("×")} + ${doc.shape_b.join("×")}`;
  const dtype = doc.dtype === "bit1" ? "1-bit packed (exact popcount)" : doc.dtype;
  const pace = `preview every ${doc.preview_every} frames` +
    (doc.preview_seconds ? ` or ${doc.preview_seconds} s` : "");
  $("#live-geometry").textContent = `${sensors}, ${dtype}; Γ ${doc.gamma_shape.join("×")}; ${pace}` +
    (doc.removed_at ? `; removed ${doc.removed_at} UTC` : "");
  $("#finish").disabled = doc.state === "finished" || doc.frames === 0;
  if (doc.dataset) {
    $("#live-dataset").textContent = `dataset ${doc.dataset}` + (doc.job ? `, job ${doc.job}` : "");
    $("#live-dataset").className = "";
  }
  if (doc.preview_error) say("#preview-info", `preview failed: ${doc.preview_error}`, true);
  state.finished = doc.state === "finished";
}

async function image(href, alt, width) {
  const r = await api(href);
  const url = URL.createObjectURL(await r.blob());
  state.urls.push(url);
  const img = new Image();
  img.alt = alt;
  if (width) img.width = width;
  img.src = url;
  await img.decode().catch(() => {});
  return img;
}

// A plane's values ([y, x], or a 2D Gamma's [x]) with its grid, fetched as float32 .npy
async function tileOf(pl) {
  const { data, shape } = parseNpy(await (await api(pl.npy)).arrayBuffer());
  return { pl, data, ny: shape.length === 2 ? shape[0] : 1, nx: shape[shape.length - 1] };
}

// The tile of a plane on the shared colour map and limits, 256 pixels wide (a 2D Gamma's profile
// as a band), with a scale bar in the acquisition's unit; returned as an image (blob: URL)
async function tileImage(t) {
  const width = 256;
  const rows = t.ny === 1 ? Math.max(8, Math.round(t.nx / 4)) : t.ny;
  const values = t.ny === 1 ? new Float32Array(rows * t.nx).map((_, i) => t.data[i % t.nx]) : t.data;
  const src = Contrast.canvasOf(values, t.nx, rows);
  const c = document.createElement("canvas");
  c.width = width;
  c.height = Math.max(1, Math.round((width * rows) / t.nx));
  const ctx = c.getContext("2d");
  ctx.imageSmoothingEnabled = false;
  ctx.drawImage(src, 0, 0, c.width, c.height);
  const dx = t.pl.x ? Math.abs(t.pl.x.step) : 0;
  if (dx > 0) {
    const s = width / (t.nx * dx);  // pixels per unit
    const len = niceLength(width / 5 / s);
    const text = withUnit(fmtNum(len), state.unit);
    ctx.fillStyle = "#fff";
    ctx.strokeStyle = "#000";
    ctx.lineWidth = 3;
    ctx.strokeRect(8, c.height - 12, len * s, 4);
    ctx.fillRect(8, c.height - 12, len * s, 4);
    ctx.font = "12px system-ui, sans-serif";
    ctx.textBaseline = "bottom";
    ctx.strokeText(text, 8, c.height - 14);
    ctx.fillText(text, 8, c.height - 14);
  }
  const blob = await new Promise((ok) => c.toBlob(ok, "image/png"));
  const url = URL.createObjectURL(blob);
  state.urls.push(url);
  const img = new Image();
  img.alt = `plane ${t.pl.index}, z = ${withUnit(t.pl.z, state.unit)}`;
  img.width = width;
  img.src = url;
  img.dataset.lo = String(Contrast.lo);
  img.dataset.hi = String(Contrast.hi);
  img.dataset.cmap = Contrast.cmap;
  await img.decode().catch(() => {});
  return img;
}

// the shared limits of the mode chosen, from every plane of the preview on show
function setLimits(mode) {
  const lim = state.limits || { lo: 0, hi: 1, min: 0, max: 1 };
  Contrast.mode = mode;
  $("#contrast-mode").value = mode;
  if (mode === "auto") { Contrast.lo = lim.lo; Contrast.hi = lim.hi; }
  else if (mode === "minmax") { Contrast.lo = lim.min; Contrast.hi = lim.max; }
  else {
    const lo = parseFloat($("#clim-lo").value), hi = parseFloat($("#clim-hi").value);
    if (Number.isFinite(lo) && Number.isFinite(hi) && hi > lo) { Contrast.lo = lo; Contrast.hi = hi; }
  }
  if (mode !== "manual") {
    $("#clim-lo").value = String(Number(Contrast.lo.toPrecision(6)));
    $("#clim-hi").value = String(Number(Contrast.hi.toPrecision(6)));
  }
  Contrast.drawBar($("#colorbar"), "value (every plane)");
}

// every tile again (the shared contrast or map changed, or a new preview came); returns the
// blob: URLs of the tiles it replaced, for the caller to revoke once they are off the page
async function drawTiles() {
  const old = state.urls;
  state.urls = [];
  const figs = await Promise.all(state.tiles.map(async (t) => {
    const fig = document.createElement("figure");
    fig.className = "panel";
    fig.dataset.index = String(t.pl.index);
    fig.appendChild(await tileImage(t));
    const cap = document.createElement("figcaption");
    cap.textContent = `z = ${withUnit(t.pl.z, state.unit)}: SNR ${fmt(t.pl.snr)}`;
    fig.appendChild(cap);
    return fig;
  }));
  $("#planes").replaceChildren(...figs);
  return old;
}

async function repaint() {
  if (!state.tiles.length) return;
  const old = await drawTiles();
  old.forEach((u) => URL.revokeObjectURL(u));
}

async function showPreview(p) {
  if (p.seq <= state.seq) return;
  state.seq = p.seq;
  $("#preview-section").hidden = false;
  state.tiles = await Promise.all(p.planes.map(tileOf));
  state.limits = robustLimits(state.tiles.map((t) => t.data));
  setLimits(Contrast.mode);
  const old = await drawTiles();
  const rows = p.planes.map((pl) => {
    const tr = document.createElement("tr");
    for (const v of [String(pl.index), withUnit(pl.z, state.unit), fmt(pl.signal), fmt(pl.noise), fmt(pl.snr)]) {
      const td = document.createElement("td");
      td.textContent = v;
      tr.appendChild(td);
    }
    return tr;
  });
  $("#noise tbody").replaceChildren(...rows);
  const depth = $("#depth");
  depth.querySelectorAll("img").forEach((el) => el.remove());
  if (p.depth) {
    depth.appendChild(await image(p.depth.png, "depth map", 384));
    say("#depth-status", "");
  }
  old.forEach((u) => URL.revokeObjectURL(u));
  const info = $("#preview-info");
  info.textContent = `#${p.seq} at ${p.frames} frames (${p.time} UTC; refocus ${p.seconds} s` +
    (p.latency_s !== null ? `, ${p.latency_s} s after the block arrived)` : ")");
  info.className = "";
  info.dataset.seq = String(p.seq);
  info.dataset.frames = String(p.frames);
}

// Server-Sent Events over fetch: "event:" and "data:" lines, a blank line ends an event
async function follow(id) {
  const ctrl = new AbortController();
  state.abort = ctrl;
  while (!ctrl.signal.aborted) {
    try {
      const r = await fetch(here(`/live/${id}/events`), { headers: headers(), signal: ctrl.signal });
      if (!r.ok) throw new Error(`${r.status}`);
      const reader = r.body.pipeThrough(new TextDecoderStream()).getReader();
      let buf = "";
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        buf += value;
        let end;
        while ((end = buf.indexOf("\n\n")) >= 0) {
          const block = buf.slice(0, end);
          buf = buf.slice(end + 2);
          let kind = "message";
          const data = [];
          for (const line of block.split("\n")) {
            if (line.startsWith("event:")) kind = line.slice(6).trim();
            else if (line.startsWith("data:")) data.push(line.slice(5).trimStart());
          }
          if (!data.length) continue;
          const doc = JSON.parse(data.join("\n"));
          if (kind === "state") showState(doc);
          else if (kind === "preview") await showPreview(doc);
        }
      }
    } catch (e) {
      if (ctrl.signal.aborted) return;
      say("#preview-info", `event stream interrupted (${e.message}); reconnecting`, true);
    }
    if (state.finished) return;
    await new Promise((ok) => setTimeout(ok, 2000));
  }
}

function watch(ev) {
  if (ev) ev.preventDefault();
  const id = $("#live-id").value;
  if (!id) return;
  if (state.abort) state.abort.abort();
  state.id = id;
  state.seq = 0;
  history.replaceState(null, "", `#live=${id}`);
  follow(id);
}

async function finish() {
  $("#finish").disabled = true;
  try {
    const r = await api(`/live/${state.id}/finish`, {
      method: "POST", headers: { "Content-Type": "application/json" },
      body: JSON.stringify({ refocus: $("#finish-refocus").checked }) });
    showState((await r.json()).live);
  } catch (e) {
    say("#live-dataset", `finish failed: ${e.message}`, true);
    $("#finish").disabled = false;
  }
}

$("#signin-form").addEventListener("submit", signIn);
$("#watch-form").addEventListener("submit", watch);
$("#finish").addEventListener("click", finish);
for (const name of Object.keys(COLORMAPS)) $("#cmap").add(new Option(name, name));
$("#cmap").addEventListener("change", () => {
  Contrast.cmap = $("#cmap").value;
  Contrast.drawBar($("#colorbar"), "value (every plane)");
  repaint();
});
$("#contrast-mode").addEventListener("change", () => { setLimits($("#contrast-mode").value); repaint(); });
for (const id of ["#clim-lo", "#clim-hi"]) {
  $(id).addEventListener("change", () => { setLimits("manual"); repaint(); });
}
if (auth.token) { $("#token").value = auth.token; }
say("#whoami", auth.token ? "" : "get a token with: cpi-cl token create --user NAME");
if (!auth.token) autoSignIn(signIn);  // a server without auth needs no token
