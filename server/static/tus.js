// A small tus 1.0 client: creation, chunked PATCH with sha256 Upload-Checksum, resume by HEAD.
"use strict";

const Tus = (() => {
  const b64 = (bytes) => {
    let s = "";
    for (let i = 0; i < bytes.length; i++) s += String.fromCharCode(bytes[i]);
    return btoa(s);
  };
  const b64text = (text) => b64(new TextEncoder().encode(text));

  async function problem(resp) {
    try { const p = await resp.json(); return `${resp.status}: ${p.detail || p.title}`; }
    catch (e) { return `${resp.status} ${resp.statusText}`; }
  }

  // upload(file, {endpoint, headers, metadata, chunkSize, onProgress}) -> upload URL
  async function upload(file, opts) {
    const chunkSize = opts.chunkSize || (1 << 20);
    const base = { "Tus-Resumable": "1.0.0", ...(opts.headers || {}) };
    const key = `tus:${file.name}:${file.size}:${file.lastModified}`;
    let url = localStorage.getItem(key);
    let offset = 0;
    if (url) {  // resume: ask the server where it stopped
      const h = await fetch(url, { method: "HEAD", headers: base });
      if (h.ok) offset = parseInt(h.headers.get("Upload-Offset"), 10);
      else { url = null; localStorage.removeItem(key); }
    }
    if (!url) {
      const meta = Object.entries({ filename: file.name, ...(opts.metadata || {}) })
        .filter(([, v]) => v !== undefined && v !== "")
        .map(([k, v]) => `${k} ${b64text(String(v))}`).join(",");
      const r = await fetch(opts.endpoint, { method: "POST", headers: {
        ...base, "Upload-Length": String(file.size), "Upload-Metadata": meta } });
      if (r.status !== 201) throw new Error(await problem(r));
      // same origin as the endpoint: the server's Location may name it by another host name
      const loc = new URL(r.headers.get("Location"), opts.endpoint);
      url = new URL(loc.pathname + loc.search, opts.endpoint).href;
      localStorage.setItem(key, url);
    }
    while (offset < file.size) {
      const chunk = new Uint8Array(await file.slice(offset, offset + chunkSize).arrayBuffer());
      const digest = new Uint8Array(await crypto.subtle.digest("SHA-256", chunk));
      const r = await fetch(url, { method: "PATCH", body: chunk, headers: {
        ...base, "Upload-Offset": String(offset), "Upload-Checksum": `sha256 ${b64(digest)}`,
        "Content-Type": "application/offset+octet-stream" } });
      if (r.status !== 204) {
        if (r.status >= 400 && r.status < 500 && r.status !== 409) localStorage.removeItem(key);
        throw new Error(await problem(r));
      }
      offset = parseInt(r.headers.get("Upload-Offset"), 10);
      if (opts.onProgress) opts.onProgress(offset, file.size);
    }
    localStorage.removeItem(key);
    return url;
  }
  return { upload };
})();
