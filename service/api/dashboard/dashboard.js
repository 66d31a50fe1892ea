// ccert dashboard: one static page over /api/v1 (no build step, no external resources).
// The token is kept in sessionStorage; every data call sends it as a Bearer token.
"use strict";
(function () {
  const API = "/api/v1";
  const TOKEN_KEY = "ccert.token";
  const POLL_MS = 3000;
  const JOBS_POLL_MS = 2000;  // the jobs and workers panel
  const JOBS_SHOWN = 15;
  const SVG_NS = "http://www.w3.org/2000/svg";
  const $ = (id) => document.getElementById(id);

  const state = { selected: null, next: null, status: null, timer: null, busy: false,
    jobsTimer: null, jobsBusy: false, live: null };

  // ------------------------------------------------------------------ helpers
  function el(tag, attrs, ...children) {
    const n = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (k === "class") n.className = v; else n.setAttribute(k, v);
    }
    for (const c of children) {
      if (c === null || c === undefined) continue;
      n.appendChild(typeof c === "object" ? c : document.createTextNode(String(c)));
    }
    return n;
  }
  function svg(tag, attrs, text) {
    const n = document.createElementNS(SVG_NS, tag);
    for (const [k, v] of Object.entries(attrs || {})) n.setAttribute(k, String(v));
    if (text !== undefined) n.textContent = text;
    return n;
  }
  function clear(n) { while (n.firstChild) n.removeChild(n.firstChild); return n; }
  function fmt(x, d) {
    if (x === null || x === undefined) return "–";
    return typeof x === "number" ? x.toFixed(d === undefined ? 3 : d) : String(x);
  }

  class ApiError extends Error {
    constructor(status, message) { super(message); this.status = status; }
  }

  function token() { return sessionStorage.getItem(TOKEN_KEY); }

  async function api(path, opts) {
    const o = Object.assign({ method: "GET", headers: {} }, opts || {});
    o.headers = Object.assign({ Authorization: "Bearer " + token(), Accept: "application/json" },
      o.headers);
    const r = await fetch(API + path, o);
    const text = await r.text();
    let body = null;
    try { body = text ? JSON.parse(text) : null; } catch (e) { body = null; }
    if (!r.ok) {
      const msg = body && body.error ? body.error : (text || r.statusText);
      throw new ApiError(r.status, r.status + ": " + msg);
    }
    return { status: r.status, body: body };
  }

  // ------------------------------------------------------------------ session
  function showLogin(message) {
    $("login").hidden = false;
    $("app").hidden = true;
    $("logout").hidden = true;
    $("login-error").textContent = message || "";
    stopPolling();
  }

  async function useToken(t) {
    sessionStorage.setItem(TOKEN_KEY, t);
    try {
      await api("/campaigns");
    } catch (e) {
      if (e.status === 401 || e.status === 403) {
        sessionStorage.removeItem(TOKEN_KEY);
        showLogin("Token refused (" + e.message + ")");
        return;
      }
    }
    $("login").hidden = true;
    $("app").hidden = false;
    $("logout").hidden = false;
    await refresh();
    refreshJobs();
    startPolling();
  }

  function startPolling() {
    stopPolling();
    state.timer = setInterval(refresh, POLL_MS);
    state.jobsTimer = setInterval(refreshJobs, JOBS_POLL_MS);
  }
  function stopPolling() {
    if (state.timer !== null) clearInterval(state.timer);
    if (state.jobsTimer !== null) clearInterval(state.jobsTimer);
    state.timer = null;
    state.jobsTimer = null;
  }

  function authFailed(e) {
    if (e instanceof ApiError && e.status === 401) {
      sessionStorage.removeItem(TOKEN_KEY);
      showLogin("The token is no longer accepted (" + e.message + ")");
      return true;
    }
    return false;
  }

  // ------------------------------------------------------------------ refresh
  async function refresh() {
    if (state.busy || !token()) return;
    state.busy = true;
    try {
      await refreshList();
      if (state.selected !== null) await refreshDetail(state.selected);
      $("refreshed").textContent = "updated " + new Date().toLocaleTimeString() +
        " · polling every " + POLL_MS / 1000 + " s";
    } finally {
      state.busy = false;
    }
  }

  async function refreshList() {
    let rows;
    try {
      rows = (await api("/campaigns")).body;
      $("campaigns-error").textContent = "";
    } catch (e) {
      if (!authFailed(e)) $("campaigns-error").textContent = e.message;
      return;
    }
    const tb = clear($("campaigns").tBodies[0]);
    for (const c of rows) {
      const tr = el("tr", { "data-id": String(c.id) },
        el("td", {}, c.id), el("td", {}, c.name),
        el("td", {}, el("span", { class: "badge " + c.status }, c.status)),
        el("td", {}, fmt(c.alpha, 2)), el("td", {}, c.strategy));
      if (c.id === state.selected) tr.className = "selected";
      tr.addEventListener("click", () => select(c.id));
      tb.appendChild(tr);
    }
    $("campaigns-empty").hidden = rows.length > 0;
  }

  function select(id) {
    state.selected = id;
    state.next = null;
    history.replaceState(null, "", "#campaign=" + id);
    $("upload-reply").textContent = "";
    $("upload-status").textContent = "";
    refresh();
    refreshJobs();
    startLive(id);
  }

  // ------------------------------------------------------------------ live tests (SSE)
  // GET /campaigns/{id}/live as Server-Sent Events, read with fetch (EventSource cannot
  // send the Authorization header); one "live" event per change of a stream.
  async function startLive(id) {
    if (state.live) state.live.abort();
    const ctl = new AbortController();
    state.live = ctl;
    $("live-error").textContent = "";
    try {
      const r = await fetch(API + "/campaigns/" + id + "/live", { signal: ctl.signal,
        headers: { Authorization: "Bearer " + token(), Accept: "text/event-stream" } });
      if (!r.ok) {
        const text = await r.text();
        let msg = text;
        try { msg = JSON.parse(text).error || text; } catch (e) { /* not JSON */ }
        $("live-error").textContent = "live view: " + r.status + ": " + msg;
        return;
      }
      const reader = r.body.getReader();
      const dec = new TextDecoder();
      let buf = "";
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        buf += dec.decode(value, { stream: true });
        let k;
        while ((k = buf.indexOf("\n\n")) >= 0) {
          const chunk = buf.slice(0, k);
          buf = buf.slice(k + 2);
          const data = chunk.split("\n").filter((l) => l.startsWith("data:"))
            .map((l) => l.slice(5).trim()).join("");
          if (data && state.selected === id) renderLive(JSON.parse(data));
        }
      }
    } catch (e) {
      if (e.name !== "AbortError") $("live-error").textContent = "live view: " + e.message;
    }
  }

  function lineChart(points, opts) {
    // points: [{x, y, lo, hi}], drawn as a line with a band; opts: {W, H, level, xlabel, ylabel}
    const W = opts.W || 360, H = opts.H || 180, L = 44, R = 10, T = 10, B = 30;
    const pw = W - L - R, ph = H - T - B;
    const xs = points.map((p) => p.x);
    let x0 = Math.min(...xs), x1 = Math.max(...xs);
    if (!(x1 > x0)) { x0 -= 1; x1 += 1; }
    const ys = points.flatMap((p) => [p.lo, p.hi, p.y]).filter((v) => isFinite(v));
    if (opts.level !== undefined) ys.push(opts.level);
    let y0 = Math.min(0, ...ys), y1 = Math.max(...ys, 1e-9);
    const X = (x) => L + (x - x0) / (x1 - x0) * pw;
    const Y = (y) => T + ph - (Math.min(Math.max(y, y0), y1) - y0) / (y1 - y0) * ph;
    const s = svg("svg", { viewBox: `0 0 ${W} ${H}`, class: "live-chart", role: "img",
      "aria-label": opts.label });
    s.appendChild(svg("rect", { x: L, y: T, width: pw, height: ph, fill: "#fbfcfe", stroke: "#c5ccd8" }));
    for (const t of [y0, (y0 + y1) / 2, y1]) {
      s.appendChild(svg("text", { x: L - 4, y: Y(t) + 3, "text-anchor": "end", "font-size": 9, fill: "#667085" }, +t.toPrecision(3)));
    }
    for (const t of [x0, (x0 + x1) / 2, x1]) {
      s.appendChild(svg("text", { x: X(t), y: T + ph + 12, "text-anchor": "middle", "font-size": 9, fill: "#667085" }, +t.toPrecision(3)));
    }
    s.appendChild(svg("text", { x: L + pw / 2, y: H - 4, "text-anchor": "middle", "font-size": 10 }, opts.xlabel));
    if (points.length) {
      const band = points.map((p) => `${X(p.x)},${Y(p.hi)}`).concat(
        points.slice().reverse().map((p) => `${X(p.x)},${Y(p.lo)}`));
      s.appendChild(svg("polygon", { points: band.join(" "), fill: "#2456c733", stroke: "none", class: "band" }));
      s.appendChild(svg("polyline", { points: points.map((p) => `${X(p.x)},${Y(p.y)}`).join(" "),
        fill: "none", stroke: "#2456c7", "stroke-width": 1.5, class: "line" }));
    }
    if (opts.level !== undefined) {
      s.appendChild(svg("line", { x1: L, x2: L + pw, y1: Y(opts.level), y2: Y(opts.level),
        stroke: "#c0392b", "stroke-dasharray": "4 3", class: "level" }));
      s.appendChild(svg("text", { x: L + pw - 2, y: Y(opts.level) - 3, "text-anchor": "end", "font-size": 9, fill: "#c0392b" }, opts.levelLabel));
    }
    return s;
  }

  function renderLive(view) {
    const box = clear($("live-streams"));
    box.dataset.views = String(Number(box.dataset.views || 0) + 1);  // views shown so far
    $("live-empty").hidden = view.streams.length > 0;
    for (const st of view.streams) {
      const rule = st.stop ? st.stop.rule : st.rule;
      const head = el("p", {},
        el("b", {}, st.controller), " — stream ", el("code", {}, st.stream_id), ": ",
        el("span", { class: "live-samples" }, st.samples + " / " + st.planned), " samples received (",
        st.periods + " periods), ",
        el("span", { class: "badge live-rule rule-" + rule }, rule),
        st.state === "finished" ? el("span", { class: "muted" },
          st.test_id ? " finished: test " + st.test_id : " finished, no record") : null);
      const why = st.stop ? el("p", { class: "live-reason" }, st.stop.reason) : null;
      const bounds = lineChart(st.bounds.map((b) => ({ x: b.periods, y: b.b_lower, lo: b.b_lower, hi: b.b_upper })),
        { label: "b⁻ and b⁺ by period", xlabel: "periods (deterministic b⁻ … b⁺)", level: view.alpha, levelLabel: "α" });
      // the running estimate lives only while the stream is open; a finished stream's
      // estimate is its test record's (ccert report / the test's page)
      const freq = st.frequency.length
        ? lineChart(st.frequency.map((f) => ({ x: f.omega, y: f.gain, lo: Math.max(0, f.gain - 2 * f.sigma), hi: f.gain + 2 * f.sigma })),
          { label: "‖T̂ e‖ over frequency", xlabel: "ω rad/s (‖T̂e‖ ± 2σ, statistical)" })
        : el("p", { class: "muted live-no-estimate" }, st.state === "finished"
          ? "‖T̂e‖: the stream is finished; its estimate is the stored test's"
          : "‖T̂e‖: no running estimate (recursive estimates need a one-experiment, zippered design; the bounds above are the periods')");
      box.appendChild(el("div", { class: "live-stream", "data-stream": st.stream_id,
        "data-samples": String(st.samples), "data-rule": rule, "data-state": st.state },
        head, why, el("div", { class: "live-charts" }, bounds, freq)));
    }
  }

  async function refreshDetail(id) {
    let st, dec;
    try {
      st = (await api("/campaigns/" + id)).body;
      dec = (await api("/campaigns/" + id + "/decisions")).body;
      $("detail-error").textContent = "";
    } catch (e) {
      if (!authFailed(e)) {
        $("detail").hidden = false;
        $("detail-error").textContent = e.message;
      }
      return;
    }
    if (state.selected !== id) return;  // another campaign was picked meanwhile
    state.status = st;
    let next = null, nextError = null;
    if (st.status === "ready" || st.status === "done") {
      try { next = (await api("/campaigns/" + id + "/next")).body; } catch (e) {
        nextError = e.message;
      }
    } else {
      nextError = st.status === "precomputing"
        ? "waiting for the precomputation to finish"
        : "no next test: the campaign is " + st.status;
    }
    state.next = next;
    $("detail").hidden = false;
    renderStatus(st);
    renderNext(next, nextError);
    renderJobs(st);
    renderMap(st, dec, next);
    renderDecisions(dec);
  }

  // ------------------------------------------------------------------ panels
  function renderStatus(st) {
    $("c-id").textContent = st.id;
    $("c-name").textContent = st.name;
    $("c-status").textContent = st.status;
    $("c-status").className = "badge " + st.status;
    const box = clear($("counts"));
    for (const k of ["controllers", "tests", "certified", "rejected", "undecided"]) {
      box.appendChild(el("div", { class: k, id: "count-" + k },
        el("b", {}, st.counts[k]), k));
    }
    $("c-levels").textContent = "α = " + fmt(st.alpha, 3) + " · strategy " + st.strategy +
      " · certify level " + fmt(st.certify_level) + " · reject level " + fmt(st.reject_level) +
      (st.band_edges ? " · " + (st.band_edges.length - 1) + " bands" : "");
    renderUploadForm(st);
  }

  // Precomputed bounds without a record are the uploader's assertion: the form is offered
  // only where the campaign accepts them (accept_asserted_bounds), and says what they become.
  function renderUploadForm(st) {
    const open = !!st.accept_asserted_bounds;
    $("upload-form").hidden = !open;
    $("upload-note").textContent = open
      ? "This campaign accepts asserted bounds: bounds posted here are your assertion, not " +
        "derived from test data. They are stored as kind \u201casserted\u201d, every decision " +
        "resting on them is labelled asserted, and no certificate is issued over them."
      : "This campaign takes raw test records only (ccert campaign upload-record): " +
        "precomputed bounds without a record would be an assertion, and it does not accept " +
        "them (create a campaign with \u201caccept_asserted_bounds\u201d: true for that).";
  }

  function renderNext(next, error) {
    const box = clear($("next"));
    if (!next) { box.appendChild(el("p", { class: "muted" }, error || "–")); return; }
    if (next.done) {
      box.appendChild(el("p", { class: "ok", id: "next-done" }, "Campaign decided: " + next.reason));
      return;
    }
    box.appendChild(el("dl", {},
      el("dt", {}, "controller"), el("dd", { id: "next-controller" }, el("b", {}, next.controller)),
      el("dt", {}, "reason"), el("dd", { id: "next-reason" }, next.reason),
      el("dt", {}, "score"), el("dd", {}, fmt(next.score, 0)),
      el("dt", {}, "predicted b"), el("dd", {}, fmt(next.predicted_b))));
    if (next.ranked && next.ranked.length > 1) {
      const t = el("table", {}, el("thead", {}, el("tr", {},
        el("th", {}, "rank"), el("th", {}, "controller"), el("th", {}, "score"),
        el("th", {}, "predicted b"))));
      const tb = el("tbody");
      next.ranked.forEach((q, i) => tb.appendChild(el("tr", {}, el("td", {}, i + 1),
        el("td", {}, q.controller), el("td", {}, fmt(q.score, 0)), el("td", {}, fmt(q.predicted_b)))));
      t.appendChild(tb);
      box.appendChild(el("p", { class: "muted" }, "Ranked candidates:"));
      box.appendChild(t);
    }
  }

  function renderJobs(st) {
    const box = clear($("jobs"));
    const jobs = Object.entries(st.jobs || {});
    const dl = el("dl", {});
    dl.appendChild(el("dt", {}, "jobs"));
    dl.appendChild(el("dd", { id: "jobs-counts" }, jobs.length
      ? jobs.map(([k, v]) => v + " " + k).join(", ") : "none"));
    dl.appendChild(el("dt", {}, "precompute"));
    const p = st.precompute;
    dl.appendChild(el("dd", {}, p ? p.status + " (attempts " + p.attempts + ")" +
      (p.error ? " — " + p.error : "") : "–"));
    box.appendChild(dl);
  }

  // the selected campaign's latest jobs and every worker (GET /jobs, GET /workers)
  async function refreshJobs() {
    const id = state.selected;
    if (state.jobsBusy || !token() || id === null) return;
    state.jobsBusy = true;
    try {
      const jobs = (await api("/jobs?campaign=" + id + "&limit=" + JOBS_SHOWN)).body;
      const workers = (await api("/workers")).body;
      if (state.selected !== id) return;  // another campaign was picked meanwhile
      $("jobs-error").textContent = "";
      renderJobTable(jobs);
      renderWorkers(workers);
    } catch (e) {
      if (!authFailed(e)) $("jobs-error").textContent = e.message;
    } finally {
      state.jobsBusy = false;
    }
  }

  function renderJobTable(out) {
    const tb = clear($("jobs-table").tBodies[0]);
    for (const j of out.jobs) {
      tb.appendChild(el("tr", { "data-job": String(j.id) }, el("td", {}, j.id),
        el("td", {}, j.kind), el("td", { class: "st-" + j.status }, j.status),
        el("td", {}, j.attempts + "/" + j.max_attempts), el("td", {}, j.lease_owner || "–"),
        el("td", {}, j.last_error || "")));
    }
    if (!out.jobs.length) {
      tb.appendChild(el("tr", {}, el("td", { colspan: "6", class: "muted" }, "no jobs")));
    }
  }

  function renderWorkers(out) {
    const tb = clear($("workers-table").tBodies[0]);
    for (const w of out.workers) {
      tb.appendChild(el("tr", { "data-worker": w.id }, el("td", {}, w.id),
        el("td", {}, w.status + (w.host ? " on " + w.host : "")),
        el("td", {}, w.running_jobs.length ? w.running_jobs.join(", ") : "–"),
        el("td", {}, w.jobs_done),
        el("td", {}, w.last_seen_at ? new Date(w.last_seen_at).toLocaleTimeString() : "–")));
    }
    if (!out.workers.length) {
      tb.appendChild(el("tr", {}, el("td", { colspan: "5", class: "muted" },
        "no workers yet")));
    }
  }

  // controller ids like "rho=(a,b)" give the 2-D certification map (Park Fig. 2.6)
  const ID_RE = /^\s*[A-Za-z_]\w*\s*=\s*\(\s*([-+0-9.eE]+)\s*,\s*([-+0-9.eE]+)\s*\)\s*$/;

  // The API lists no tests: a controller counts as tested when a decision names one of its
  // tests ("T<k>:<id>") or when it was seen with status "tested" during this session (a
  // tested controller later certified by another test's ν-gap ball is otherwise invisible).
  const seenTested = {};
  function classify(dec) {
    const tested = seenTested[dec.campaign] || (seenTested[dec.campaign] = new Set());
    for (const c of dec.controllers) {
      if (c.status === "tested") tested.add(c.controller);
      for (const t of c.tests || []) {
        const m = /^T\d+:(.*)$/.exec(String(t));
        if (m) tested.add(m[1]);
      }
    }
    const out = {};
    for (const c of dec.controllers) {
      const t = tested.has(c.controller);
      const o = c.outcome;
      out[c.controller] = o === "certified" ? (t ? "tested-certified" : "certified")
        : o === "rejected" ? (t ? "tested-rejected" : "rejected") : (t ? "tested" : "untested");
    }
    return out;
  }

  const CLASSES = {
    "untested": "untested",
    "certified": "certified (not tested)",
    "tested-certified": "tested and certified",
    "tested-rejected": "tested and rejected",
    "rejected": "rejected (not tested)",
    "tested": "tested, undecided",
  };

  function marker(cls, x, y, r) {
    const g = svg("g", { class: "mk " + cls });
    if (cls === "untested") {
      g.appendChild(svg("circle", { cx: x, cy: y, r: r * 0.8, fill: "#fff", stroke: "#98a2b3", "stroke-width": 1.5 }));
    } else if (cls === "certified") {
      g.appendChild(svg("circle", { cx: x, cy: y, r: r * 0.8, fill: "#1a8a3a" }));
    } else if (cls === "tested-certified") {
      g.appendChild(svg("rect", { x: x - r, y: y - r, width: 2 * r, height: 2 * r, fill: "#1a8a3a", stroke: "#0b3d19", "stroke-width": 1.5 }));
    } else if (cls === "tested-rejected") {
      g.appendChild(svg("rect", { x: x - r, y: y - r, width: 2 * r, height: 2 * r, fill: "#c62828", stroke: "#5c0f0f", "stroke-width": 1.5 }));
    } else if (cls === "rejected") {
      const d = r * 0.8;
      g.appendChild(svg("path", { d: `M${x - d},${y - d}L${x + d},${y + d}M${x - d},${y + d}L${x + d},${y - d}`, stroke: "#c62828", "stroke-width": 2.5 }));
    } else {
      g.appendChild(svg("path", { d: `M${x},${y - r}L${x + r},${y + r * 0.8}L${x - r},${y + r * 0.8}Z`, fill: "#e08a00" }));
    }
    return g;
  }

  function ticks(vals) {
    const u = Array.from(new Set(vals)).sort((a, b) => a - b);
    if (u.length <= 9) return u;
    const lo = u[0], hi = u[u.length - 1], out = [];
    for (let i = 0; i <= 5; i++) out.push(lo + (hi - lo) * i / 5);
    return out;
  }

  function renderMap(st, dec, next) {
    const box = clear($("map"));
    const legend = clear($("legend"));
    const cls = classify(dec);
    const pts = [];
    for (const c of dec.controllers) {
      const m = ID_RE.exec(c.controller);
      if (!m) { pts.length = 0; break; }
      pts.push({ id: c.controller, a: parseFloat(m[1]), b: parseFloat(m[2]), cls: cls[c.controller] });
    }
    const used = new Set(Object.values(cls));
    if (pts.length === 0 || pts.some((p) => !isFinite(p.a) || !isFinite(p.b))) {
      // no 2-parameter ids: a list of controllers by class instead
      box.appendChild(el("p", { class: "muted" }, "Controller ids carry no (a,b) parameters: list view."));
      const ul = el("ul", { id: "map-list" });
      for (const c of dec.controllers) {
        ul.appendChild(el("li", { class: "st-" + (c.outcome || c.status) }, c.controller + " — " +
          CLASSES[cls[c.controller]] + (next && next.controller === c.controller ? "  ← next" : "")));
      }
      box.appendChild(ul);
      return;
    }
    const W = 520, H = 400, L = 56, R = 16, T = 14, B = 44;
    const as = pts.map((p) => p.a), bs = pts.map((p) => p.b);
    let [a0, a1] = [Math.min(...as), Math.max(...as)], [b0, b1] = [Math.min(...bs), Math.max(...bs)];
    if (a0 === a1) { a0 -= 1; a1 += 1; }
    if (b0 === b1) { b0 -= 1; b1 += 1; }
    const nx = new Set(as).size, ny = new Set(bs).size;
    const pw = W - L - R, ph = H - T - B;
    const r = Math.max(3, Math.min(12, 0.32 * Math.min(pw / Math.max(nx, 1), ph / Math.max(ny, 1))));
    const pad = r + 4;
    const X = (a) => L + pad + (a - a0) / (a1 - a0) * (pw - 2 * pad);
    const Y = (b) => T + ph - pad - (b - b0) / (b1 - b0) * (ph - 2 * pad);
    const s = svg("svg", { id: "map-svg", viewBox: `0 0 ${W} ${H}`, role: "img",
      "aria-label": "certification map" });
    s.appendChild(svg("rect", { x: L, y: T, width: pw, height: ph, fill: "#fbfcfe", stroke: "#c5ccd8" }));
    for (const t of ticks(as)) {
      s.appendChild(svg("line", { x1: X(t), x2: X(t), y1: T, y2: T + ph, stroke: "#eceff4" }));
      s.appendChild(svg("text", { x: X(t), y: T + ph + 14, "text-anchor": "middle", "font-size": 10, fill: "#667085" }, +t.toFixed(3)));
    }
    for (const t of ticks(bs)) {
      s.appendChild(svg("line", { x1: L, x2: L + pw, y1: Y(t), y2: Y(t), stroke: "#eceff4" }));
      s.appendChild(svg("text", { x: L - 6, y: Y(t) + 3, "text-anchor": "end", "font-size": 10, fill: "#667085" }, +t.toFixed(3)));
    }
    const name = (/^\s*([A-Za-z_]\w*)/.exec(pts[0].id) || [null, "ρ"])[1];
    s.appendChild(svg("text", { x: L + pw / 2, y: H - 8, "text-anchor": "middle", "font-size": 12 }, name + "₁"));
    s.appendChild(svg("text", { x: 14, y: T + ph / 2, "text-anchor": "middle", "font-size": 12,
      transform: `rotate(-90 14 ${T + ph / 2})` }, name + "₂"));
    for (const p of pts) {
      const g = marker(p.cls, X(p.a), Y(p.b), r);
      g.setAttribute("data-controller", p.id);
      g.appendChild(svg("title", {}, p.id + ": " + CLASSES[p.cls]));
      s.appendChild(g);
    }
    if (next && !next.done && next.controller) {
      const p = pts.find((q) => q.id === next.controller);
      if (p) {
        s.appendChild(svg("circle", { id: "map-next", cx: X(p.a), cy: Y(p.b), r: r + 5, fill: "none",
          stroke: "#2456c7", "stroke-width": 2.5, "stroke-dasharray": "4 2" }));
        used.add("next");
      }
    }
    box.appendChild(s);
    for (const [k, label] of Object.entries(CLASSES)) {
      if (!used.has(k) && !["untested", "certified", "tested-certified", "tested-rejected"].includes(k)) continue;
      const ls = svg("svg", { width: 18, height: 18, viewBox: "0 0 18 18" });
      ls.appendChild(marker(k, 9, 9, 6));
      legend.appendChild(el("span", {}, ls, " " + label));
    }
    if (used.has("next")) {
      const ls = svg("svg", { width: 18, height: 18, viewBox: "0 0 18 18" });
      ls.appendChild(svg("circle", { cx: 9, cy: 9, r: 7, fill: "none", stroke: "#2456c7", "stroke-width": 2, "stroke-dasharray": "3 2" }));
      legend.appendChild(el("span", {}, ls, " proposed next test"));
    }
  }

  function renderDecisions(dec) {
    const tb = clear($("decisions").tBodies[0]);
    for (const c of dec.controllers) {
      const st = c.outcome || c.status;
      tb.appendChild(el("tr", {}, el("td", {}, c.controller),
        el("td", { class: "st-" + st }, st),
        el("td", {}, (c.tests || []).join(", ") || "–"),
        el("td", {}, c.inequality || "–"),
        el("td", { class: c.bound === "asserted" ? "kind-asserted" : "" },
          c.bound_label || c.bound || "–")));
    }
    const n = dec.controllers.filter((c) => c.bound === "asserted").length;
    $("decisions-asserted").hidden = n === 0;
    $("decisions-asserted").textContent = n + " decision(s) rest on ASSERTED bounds " +
      "(uploaded without a raw record): the uploader's word, not derived from test data.";
  }

  // ------------------------------------------------------------------ upload
  async function upload(ev) {
    ev.preventDefault();
    const out = $("upload-reply"), status = $("upload-status");
    out.textContent = "";
    status.className = "";
    if (state.selected === null) { status.textContent = "pick a campaign first"; return; }
    let body;
    try { body = JSON.parse($("upload-body").value); } catch (e) {
      status.className = "error";
      status.textContent = "not valid JSON: " + e.message;
      return;
    }
    const headers = { "Content-Type": "application/json" };
    const key = $("upload-key").value.trim();
    if (key) headers["Idempotency-Key"] = key;
    try {
      const r = await api("/campaigns/" + state.selected + "/tests",
        { method: "POST", headers: headers, body: JSON.stringify(body) });
      status.className = "ok";
      status.textContent = (r.status === 201 ? "recorded " : "already recorded ") +
        (r.body && r.body.test_id ? r.body.test_id : "") + " (HTTP " + r.status + ")";
      out.textContent = JSON.stringify(r.body, null, 2);
      refresh();
    } catch (e) {
      if (authFailed(e)) return;
      status.className = "error";
      status.textContent = "upload refused: " + e.message;
    }
  }

  function template() {
    const n = state.next, st = state.status;
    const rec = { controller_id: n && n.controller ? n.controller :
      (st && st.controller_ids.length ? st.controller_ids[0] : ""),
      b_lower: 0.0, b_upper: 1.0, kind: "deterministic", stable: true };
    $("upload-body").value = JSON.stringify(rec, null, 2);
  }

  // ------------------------------------------------------------------ start
  function start() {
    $("login-form").addEventListener("submit", (ev) => {
      ev.preventDefault();
      const t = $("token").value.trim();
      if (t) useToken(t);
    });
    $("logout").addEventListener("click", () => {
      sessionStorage.removeItem(TOKEN_KEY);
      state.selected = null;
      $("detail").hidden = true;
      showLogin("");
    });
    $("upload-form").addEventListener("submit", upload);
    $("upload-template").addEventListener("click", template);
    const m = /campaign=(\d+)/.exec(location.hash);
    if (m) state.selected = parseInt(m[1], 10);
    if (token()) useToken(token()); else showLogin("");
  }
  start();
})();
