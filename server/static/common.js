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
