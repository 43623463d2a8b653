// The live acquisition page: sign in, pick an acquisition (#live=ID), follow its event stream
// (GET /live/{id}/events, read with fetch so that the bearer token goes in a header, not in the
// URL), show every refreshed preview: the planes, the per-plane noise, the depth map.
"use strict";

const state = { id: null, abort: null, urls: [], seq: 0, finished: false };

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

async function showPreview(p) {
  if (p.seq <= state.seq) return;
  state.seq = p.seq;
  $("#preview-section").hidden = false;
  const old = state.urls;
  state.urls = [];
  const figs = await Promise.all(p.planes.map(async (pl) => {
    const fig = document.createElement("figure");
    fig.className = "panel";
    fig.dataset.index = String(pl.index);
    fig.appendChild(await image(pl.png, `plane ${pl.index}, z = ${pl.z}`, 256));
    const cap = document.createElement("figcaption");
    cap.textContent = `z = ${pl.z}: SNR ${fmt(pl.snr)}`;
    fig.appendChild(cap);
    return fig;
  }));
  $("#planes").replaceChildren(...figs);
  const rows = p.planes.map((pl) => {
    const tr = document.createElement("tr");
    for (const v of [String(pl.index), String(pl.z), fmt(pl.signal), fmt(pl.noise), fmt(pl.snr)]) {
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
if (auth.token) { $("#token").value = auth.token; }
say("#whoami", auth.token ? "" : "get a token with: cpi-cl token create --user NAME");
