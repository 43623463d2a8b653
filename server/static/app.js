// The service's page: sign in, upload (tus), submit, job list with live progress, job viewer.
"use strict";

// the token: common.js, in sessionStorage; versions before kept it on disk
localStorage.removeItem("cpi-token");
const state = { job: null, timer: null, urls: [] };

async function blobUrl(href) {
  const r = await api(href);
  const url = URL.createObjectURL(await r.blob());
  state.urls.push(url);
  return url;
}

async function signIn(ev) {
  await signInWith(ev, async () => {
    await api("/jobs?limit=1");
    say("#whoami", "signed in");
    state.signedIn = true;
    await refreshDatasets();
    await refreshJobs();
    if (!state.timer) state.timer = setInterval(tick, 700);
    openLinkedJob();
  });
}

// Length units: the datasets listing gives each dataset's canonical unit id (cpi_cl.model.units):
// m, cm, mm, um, nm, or "unknown" when the file does not say. Nothing is assumed.
const UNIT_SYMBOLS = { m: "m", cm: "cm", mm: "mm", um: "µm", "µm": "µm", nm: "nm" };

function unitSymbol(unit) {
  return UNIT_SYMBOLS[unit] || "unknown unit";
}

// the unit every length of the form is in: the override if one is chosen, else the chosen
// dataset's; null when no dataset is chosen
function formUnit() {
  if ($("#unit").value) return $("#unit").value;
  const d = (state.datasets || {})[$("#dataset").value];
  return d ? (d.unit || "unknown") : null;
}

// label every length field with its unit (the dataset's, or "unknown unit" said plainly)
function showUnits() {
  const unit = formUnit();
  const text = unit === null ? "(in the dataset's unit: choose a dataset)" : `(${unitSymbol(unit)})`;
  for (const el of document.querySelectorAll("#submit-form .unit")) {
    el.textContent = text;
    el.dataset.unit = unit === null ? "" : unit;
  }
  const d = (state.datasets || {})[$("#dataset").value];
  if (d) {
    const known = d.unit && d.unit !== "unknown";
    const sym = known ? unitSymbol(d.unit) : "unknown unit";
    const pair = (v) => (Array.isArray(v) ? (v[0] === v[1] ? `${v[0]}` : `(${v.join(", ")})`) : `${v}`);
    const geo = ["pitch_a", "pitch_b", "offset_a", "offset_b"].filter((k) => d[k] !== undefined)
      .map((k) => `${k.replace("_", " ")} ${pair(d[k])} ${sym}`).join(", ");
    $("#dataset-unit").textContent =
      `lengths in ${known ? sym : "an unknown unit (the file does not say)"}${geo ? "; " + geo : ""}`;
  } else {
    $("#dataset-unit").textContent = "";
  }
  const up = $("#upload-unit").value;
  const pitch = document.querySelector(".unit[data-for=pitch]");
  pitch.textContent = up ? `(${unitSymbol(up)})` : "(the file's unit; unknown if it has none)";
  pitch.dataset.unit = up;
}

async function refreshDatasets(select) {
  const r = await (await api("/datasets")).json();
  const sel = $("#dataset");
  const keep = select || sel.value;
  sel.innerHTML = "";
  state.datasets = {};
  for (const d of r.datasets.filter((d) => d.kind === "gamma")) {
    state.datasets[d.id] = d;
    const o = document.createElement("option");
    o.value = d.id;
    o.dataset.unit = d.unit || "unknown";
    o.textContent = `${d.filename} ${JSON.stringify(d.shape)} (${d.id.slice(0, 8)}, ${unitSymbol(d.unit)})`;
    sel.appendChild(o);
  }
  if (keep && state.datasets[keep]) sel.value = keep;
  showUnits();
  showSetup();
}

// The setup the chosen dataset records (its file's or its upload's "setup": preset, optics model
// with the lengths it knows, flips), shown, and its model and lengths put into the form. The
// flip fields' empty choice sends no flip, so the service applies the dataset's flips (or none
// when it records no setup: the orientation is unknown then, and nothing is flipped).
function setupText(rec, sym) {
  const optics = rec.optics || {};
  const lengths = ["f", "za", "zb"].filter((k) => optics[k] != null).map((k) => `${k} ${optics[k]} ${sym}`)
    .concat(["ma", "mb"].filter((k) => optics[k] != null).map((k) => `${k} ${optics[k]}`));
  const name = rec.setup ? `${rec.setup} (${optics.model})` : optics.model;
  const ap = rec.aperture != null ? `, aperture radius ${rec.aperture} ${sym}` : "";
  return `${name}${lengths.length ? ", " + lengths.join(", ") : ""}; flip D_A ${rec.flip_a}, ` +
    `flip D_B ${rec.flip_b}${ap}`;
}

function showSetup() {
  const d = (state.datasets || {})[$("#dataset").value];
  const rec = d && d.setup;
  const el = $("#dataset-setup");
  el.dataset.source = rec ? "dataset" : "none";
  for (const [sel, key] of [["#flipa", "flip_a"], ["#flipb", "flip_b"]]) {
    const opts = $(sel).options;
    opts[0].textContent = rec ? `as the dataset: ${rec[key]}` : "none";
    opts[1].hidden = !rec;  // "none" over the dataset's flip
  }
  if (!d) { el.textContent = ""; return; }
  if (!rec) {
    el.textContent = "orientation unknown: nothing flipped (the dataset records no setup; " +
      "choose flips below if your instrument mirrors an arm)";
    return;
  }
  el.textContent = `setup from the dataset: ${setupText(rec, unitSymbol(d.unit))}`;
  const optics = rec.optics || {};
  if ([...$("#model").options].some((o) => o.value === optics.model)) {
    $("#model").value = optics.model;
    $("#model").dispatchEvent(new Event("change"));
  }
  for (const k of ["f", "za", "zb", "ma", "mb"]) {
    if (optics[k] != null) $(`#${k}`).value = String(optics[k]);
  }
}

async function doUpload() {
  const file = $("#file").files[0];
  if (!file) { say("#upload-status", "choose a file first", true); return; }
  const pitch = $("#pitch").value.trim();
  say("#upload-status", "uploading…");
  try {
    const url = await Tus.upload(file, {
      endpoint: new URL("/uploads", location.href).href, headers: headers(),
      metadata: {
        ...(pitch ? { pitch_a: pitch, pitch_b: pitch } : {}),
        ...($("#upload-unit").value ? { unit: $("#upload-unit").value } : {}),
      },
      chunkSize: 256 * 1024,
      onProgress: (done, total) => { $("#upload-progress").value = (100 * done) / total; },
    });
    const id = url.split("/").pop();
    const d = await (await api(`/datasets/${id}`)).json();
    say("#upload-status", `dataset ${id} ${JSON.stringify(d.shape)}`);
    $("#upload-status").dataset.id = id;
    await refreshDatasets(id);
  } catch (e) {
    say("#upload-status", `upload failed: ${e.message}`, true);
  }
}

function number(sel) { return parseFloat($(sel).value); }

async function submit(ev) {
  ev.preventDefault();
  const model = $("#model").value;
  const optics = model === "clm"
    ? { model, f: number("#f"), ma: number("#ma"), mb: number("#mb") }
    : { model, f: number("#f"), za: number("#za"), zb: number("#zb") };
  const inputs = {
    dataset: $("#dataset").value, optics,
    z_range: [number("#zstart"), number("#zstop"), number("#zstep")],
    transform: $("#transform").value, flip_a: $("#flipa").value, flip_b: $("#flipb").value,
    correction: $("#correction").checked,
  };
  if ($("#aperture").value !== "") inputs.aperture = number("#aperture");
  if ($("#unit").value) inputs.unit = $("#unit").value;
  try {
    const r = await api("/processes/refocus/execution", {
      method: "POST", body: JSON.stringify({ inputs }),
      headers: { "Content-Type": "application/json" } });
    const st = await r.json();
    say("#submit-status", `job ${st.jobID} accepted`);
    await refreshJobs();
    openJob(st.jobID);
  } catch (e) {
    say("#submit-status", `refused: ${e.message}`, true);
  }
}

async function refreshJobs() {
  const r = await (await api("/jobs?limit=50")).json();
  const body = $("#jobs tbody");
  body.innerHTML = "";
  for (const j of r.jobs) {
    const tr = document.createElement("tr");
    tr.dataset.job = j.jobID;
    tr.dataset.status = j.status;
    tr.innerHTML = `<td><code>${j.jobID.slice(0, 8)}</code></td><td>${j.processID}</td>
      <td class="status-${j.status}">${j.status}${j.reason ? " (" + j.reason + ")" : ""}</td>
      <td><progress max="100" value="${j.progress}"></progress> ${j.progress}%</td>
      <td>${(j.created || "").replace("T", " ").slice(0, 19)}</td><td></td>`;
    tr.addEventListener("click", () => openJob(j.jobID));
    body.appendChild(tr);
  }
}

async function tick() {
  try {
    await refreshJobs();
    if (state.job) await showJob();
  } catch (e) { /* keep polling */ }
}

function openJob(id) {
  if (state.job !== id) {
    state.urls.forEach((u) => URL.revokeObjectURL(u));
    state.urls = [];
    state.results = null;
    Viewer.close();
    $("#viewer").hidden = true;
  }
  state.job = id;
  // a deep link to this job: reloading or sharing the address opens it again
  if (location.hash !== `#job=${id}`) history.replaceState(null, "", `#job=${id}`);
  $("#job-section").hidden = false;
  $("#job-id").textContent = id;
  showJob();
}

async function showJob() {
  const id = state.job;
  const st = await (await api(`/jobs/${id}`)).json();
  $("#job-status").textContent = `${st.status} ${st.progress}%`;
  $("#job-status").className = `status-${st.status}`;
  $("#job-section").dataset.status = st.status;
  $("#job-message").textContent = st.message || "";
  if (st.status === "successful" && !state.results) await showResults(id, st);
}

// " (N KiB)" when the link says its length; a format derived on first download does not
// know it before then
function size(link) {
  return link.length == null ? "" : ` (${(link.length / 1024).toFixed(0)} KiB)`;
}

// the results document holds the declared outputs (stack, previews, depth); every format's
// link is in the job's own document (st.manifest)
async function showResults(id, st) {
  const res = await (await api(`/jobs/${id}/results`)).json();
  state.results = res;
  // the stack's lengths (z of each plane, the depth map) are in its unit (meta.unit)
  state.resultUnit = (st.manifest.meta || {}).unit || "unknown";
  $("#zlabel").dataset.unit = state.resultUnit;
  $("#depth-unit").textContent = `(z of best focus, ${unitSymbol(state.resultUnit)})`;
  const slider = $("#zslider");
  slider.max = String(Math.max(res.previews.length - 1, 0));
  slider.value = "0";
  // the viewer (viewer.js): plane, sections, 3D view from the job's view routes
  try {
    await Viewer.open(id, 0);
  } catch (e) {
    say("#cursor", `the viewer could not open the stack: ${e.message}`, true);
  }
  await showPlane();
  if (res.depth) $("#depth img").src = await blobUrl(res.depth.href);
  const dl = $("#downloads");
  dl.innerHTML = "";
  for (const [fmt, link] of Object.entries(st.manifest.formats)) {
    const b = document.createElement("button");
    b.type = "button";
    b.dataset.format = fmt;
    b.textContent = `download ${fmt}: ${link.href.split("/").pop()}${size(link)}`;
    b.title = link.type;
    b.addEventListener("click", () => download(link.href));
    dl.appendChild(b);
  }
  // the projections and the depth map the job also wrote (MIP, contact sheet, all-in-focus
  // image, depth.tif in the stack's unit, xz for 2D stacks)
  for (const [name, link] of Object.entries(st.manifest.extras || {})) {
    const b = document.createElement("button");
    b.type = "button";
    b.dataset.extra = name;
    b.textContent = `${name}${size(link)}`;
    b.addEventListener("click", () => download(link.href));
    dl.appendChild(b);
  }
  $("#viewer").hidden = false;
}

async function showPlane() {
  const res = state.results;
  if (!res || !res.previews.length) return;
  const k = parseInt($("#zslider").value, 10);
  const p = res.previews[k];
  const u = state.resultUnit || "unknown";
  $("#zlabel").textContent = UNIT_SYMBOLS[u] ? `z = ${p.z} ${UNIT_SYMBOLS[u]}` : `z = ${p.z} (unknown unit)`;
  Viewer.setPlane(k).catch(() => { /* a plane that did not load stays as it was */ });
  const ticket = (state.planeTicket = (state.planeTicket || 0) + 1);
  const url = await blobUrl(p.href);
  if (ticket !== state.planeTicket) return;  // the slider moved on while this one loaded
  const img = $("#preview img");
  img.src = url;
  img.dataset.index = String(k);
}

async function download(href) {
  const r = await api(href);
  const name = href.split("/").pop();
  const a = document.createElement("a");
  a.href = URL.createObjectURL(await r.blob());
  a.download = name;
  document.body.appendChild(a);
  a.click();
  a.remove();
}

async function cancel() {
  if (!state.job) return;
  await api(`/jobs/${state.job}`, { method: "DELETE" });
  state.results = null;
  Viewer.close();
  $("#viewer").hidden = true;
  await tick();
}

$("#signin-form").addEventListener("submit", signIn);
$("#upload").addEventListener("click", doUpload);
$("#submit-form").addEventListener("submit", submit);
$("#zslider").addEventListener("input", showPlane);
$("#dataset").addEventListener("change", showUnits);
$("#dataset").addEventListener("change", showSetup);
$("#unit").addEventListener("change", showUnits);
$("#upload-unit").addEventListener("change", showUnits);
$("#cancel").addEventListener("click", cancel);
$("#model").addEventListener("change", () => {
  const clm = $("#model").value === "clm";
  document.querySelector(".clm").hidden = !clm;
  document.querySelector(".ap").hidden = clm;
});
// ``#job=ID`` in the address opens that job once signed in
function openLinkedJob() {
  const m = /^#job=([0-9a-f]{32})$/.exec(location.hash);
  if (m && state.job !== m[1]) openJob(m[1]);
}
window.addEventListener("hashchange", () => { if (state.signedIn) openLinkedJob(); });

$("#token").value = auth.token;
showUnits();
if (auth.token) {
  signIn();
} else {
  say("#whoami", "not signed in: paste a token from `cpi-cl token create --user NAME` " +
      "(leave it empty if the server runs with --no-auth) and press sign in");
  autoSignIn(signIn);  // a server without auth needs no token
}
