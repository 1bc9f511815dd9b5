// Hermes Traffic Monitor: a live view of /v1/monitor (JSON, one object per intersection group per tick).
// No libraries, no network but Hermes itself.  Every string from the wire goes through textContent.
// A site of a Hermes cluster (--nats) says which site it is, which site owns the intersection, whether it
// is cut off from NATS, and for each vehicle the sites it is connected at: the page then shows the vehicles
// of every site ("all sites") or those of one site (?site=NAME, or the selector).
"use strict";
(function () {
  const params = new URLSearchParams(location.search);
  const token = params.get("token") || "";
  let selected = params.get("intersection") || "";
  let siteFilter = params.get("site") || "";  // "": all sites
  let guessed = false;  // selected is only the first group an update came for: a configured one wins
  const TYPES = ["unknown", "car", "truck", "bus", "emergency"];
  const AUTOMATION = ["unknown", "autonomous", "human"];
  const MODES = ["idle", "cooperative", "fallback", "fallback-continue", "passive", "crossed"];
  const COLOURS = ["#2f7de1", "#e1572f", "#2fa84f", "#9b3fe1", "#e1b12f", "#2fc4d6", "#d62f8c", "#6b7a8f"];
  const groups = new Map();        // name -> latest doc
  const geometry = new Map();      // name -> intersection JSON
  const rtt = new Map();           // whoami -> [[t, ms], ...]
  const arrivals = [];             // receipt times of the selected group's updates
  const $ = (id) => document.getElementById(id);
  const select = $("group");
  const siteSelect = $("site");
  const siteNames = new Set();
  let clusterMode = false;  // a site of a cluster: its documents name it
  let colourOf = new Map();

  function authHeaders() { return token ? { Authorization: "Bearer " + token } : {}; }

  fetch("/v1/intersections", { headers: authHeaders() })
    .then((r) => (r.ok ? r.json() : { intersections: [] }))
    .then((doc) => {
      for (const i of doc.intersections || []) geometry.set(i.name, i);
      if ((!selected || guessed) && geometry.size) { selected = geometry.keys().next().value; guessed = false; }
      refreshSelect();
    })
    .catch(() => {});

  function refreshSelect() {
    const names = new Set([...geometry.keys(), ...groups.keys()]);
    const have = [...select.options].map((o) => o.value);
    for (const n of names) {
      if (!have.includes(n)) {
        const o = document.createElement("option");
        o.value = n; o.textContent = n; select.appendChild(o);
      }
    }
    if (selected) select.value = selected;
  }
  select.addEventListener("change", () => { selected = select.value; guessed = false; arrivals.length = 0; rtt.clear(); draw(); });

  function noteSites(doc) {
    if (typeof doc.site !== "string") return;  // a single Hermes: no sites
    clusterMode = true;
    document.body.classList.add("cluster");
    const names = [doc.site, doc.owner];
    for (const v of doc.vehicles || []) for (const s of v.sites || []) names.push(s);
    let added = false;
    for (const n of names) {
      if (typeof n === "string" && n && !siteNames.has(n)) { siteNames.add(n); added = true; }
    }
    if (siteFilter && !siteNames.has(siteFilter)) { siteNames.add(siteFilter); added = true; }
    if (!added) return;
    const keep = siteSelect.options[0];
    const opts = [...siteNames].sort().map((n) => {
      const o = document.createElement("option"); o.value = n; o.textContent = n; return o;
    });
    siteSelect.replaceChildren(keep, ...opts);
    siteSelect.value = siteFilter;
  }
  siteSelect.addEventListener("change", () => { siteFilter = siteSelect.value; draw(); });
  const atSite = (v) => !clusterMode || !siteFilter || (v.sites || []).includes(siteFilter);

  function connect() {
    const q = new URLSearchParams();
    if (token) q.set("token", token);
    const url = (location.protocol === "https:" ? "wss:" : "ws:") + "//" + location.host + "/v1/monitor?" + q;
    const ws = new WebSocket(url);
    ws.onopen = () => { $("link").textContent = "up"; $("link").className = "up"; };
    ws.onclose = (ev) => {
      $("link").textContent = "down (" + ev.code + ")"; $("link").className = "down";
      setTimeout(connect, ev.code === 4401 ? 10000 : 1000);
    };
    ws.onmessage = (ev) => {
      let doc;
      try { doc = JSON.parse(ev.data); } catch (e) { return; }
      if (typeof doc !== "object" || doc === null || typeof doc.intersection !== "string") return;
      const isNew = !groups.has(doc.intersection);
      groups.set(doc.intersection, doc);
      if (!selected) { selected = doc.intersection; guessed = true; }
      if (isNew) refreshSelect();
      noteSites(doc);
      if (doc.intersection === selected) onUpdate(doc);
    };
  }

  function onUpdate(doc) {
    const now = performance.now();
    arrivals.push(now);
    while (arrivals.length && arrivals[0] < now - 2000) arrivals.shift();
    const t = Date.now() / 1000;
    for (const v of doc.vehicles || []) {
      if (!rtt.has(v.whoami)) rtt.set(v.whoami, []);
      const s = rtt.get(v.whoami);
      if (v.active && v.latency > 0) s.push([t, v.latency]);
      while (s.length && s[0][0] < t - 30) s.shift();
    }
    scheduleDraw();
  }

  let pending = false;
  function scheduleDraw() { if (!pending) { pending = true; requestAnimationFrame(() => { pending = false; draw(); }); } }

  // WGS84 -> local east/north metres around a centre (tangent plane; exact to millimetres within a few km).
  function enu(lat, lon, c) {
    const a = 6378137.0, e2 = 6.69437999014e-3, rad = Math.PI / 180;
    const s = Math.sin(c.lat * rad), w = 1 - e2 * s * s;
    const N = a / Math.sqrt(w), M = (a * (1 - e2)) / (w * Math.sqrt(w));
    return [(lon - c.lon) * rad * N * Math.cos(c.lat * rad), (lat - c.lat) * rad * M];
  }

  function draw() {
    const doc = groups.get(selected);
    const geo = geometry.get(selected);
    const vehicles = doc ? (doc.vehicles || []).filter(atSite) : [];
    // the group's connected nodes; of one site's vehicles, those of them that are active
    $("nodes").textContent = !doc ? "0" : clusterMode && siteFilter ? String(vehicles.filter((v) => v.active).length) : String(doc.connectedNodes);
    const cluster = doc && typeof doc.site === "string";
    $("here").textContent = cluster ? doc.site : "-";
    $("owner").textContent = cluster ? doc.owner || "none" : "-";
    $("cutoff").textContent = cluster && doc.cutOff ? "cut off from NATS" : "";
    $("seq").textContent = doc ? String(doc.globalSequence) : "-";
    $("epoch").textContent = doc ? String(doc.serverEpoch) : "-";
    $("rate-set").textContent = doc ? "(set " + doc.rate + ")" : "";
    const span = arrivals.length > 1 ? (arrivals[arrivals.length - 1] - arrivals[0]) / 1000 : 0;
    $("rate").textContent = span > 0 ? ((arrivals.length - 1) / span).toFixed(1) : "-";
    const ctl = doc && doc.control ? doc.control : { priorityVehicle: "", forcedOrder: [] };
    const parts = [];
    if (ctl.priorityVehicle) parts.push("priority " + ctl.priorityVehicle);
    if (ctl.forcedOrder && ctl.forcedOrder.length) parts.push("order " + ctl.forcedOrder.join(" > "));
    $("control").textContent = parts.join(", ");
    vehicles.forEach((v, i) => { if (!colourOf.has(v.whoami)) colourOf.set(v.whoami, COLOURS[colourOf.size % COLOURS.length]); });
    drawMap(vehicles, geo);
    drawTable(vehicles);
    drawRtt(new Set(vehicles.map((v) => v.whoami)));
  }

  function centreOf(vehicles, geo) {
    if (geo) return geo.centre;
    const ok = vehicles.filter((v) => v.latitude !== null && v.longitude !== null);
    if (!ok.length) return null;
    return { lat: ok.reduce((s, v) => s + v.latitude, 0) / ok.length, lon: ok.reduce((s, v) => s + v.longitude, 0) / ok.length };
  }

  function drawMap(vehicles, geo) {
    const cv = $("map"), g = cv.getContext("2d"), W = cv.width, H = cv.height;
    g.clearRect(0, 0, W, H);
    const c = centreOf(vehicles, geo);
    if (!c) { g.fillStyle = "#777"; g.fillText("no vehicles yet", 10, 20); return; }
    const pts = vehicles.filter((v) => v.latitude !== null).map((v) => enu(v.latitude, v.longitude, c));
    let R = geo ? geo.cooperationZoneRadius * 1.1 : 50;
    for (const [e, n] of pts) R = Math.max(R, Math.abs(e) * 1.1 + 10, Math.abs(n) * 1.1 + 10);
    const k = Math.min(W, H) / (2 * R);
    const X = (e) => W / 2 + e * k, Y = (n) => H / 2 - n * k;
    if (geo) {
      g.fillStyle = "#e4f1ff"; g.strokeStyle = "#7fa9d8";
      g.beginPath(); g.arc(X(0), Y(0), geo.cooperationZoneRadius * k, 0, 2 * Math.PI); g.fill(); g.stroke();
      g.strokeStyle = "#9aa3ad"; g.lineWidth = Math.max(2, 7 * k);
      for (const p of Object.values(geo.paths)) {
        g.beginPath(); p.points.forEach(([e, n], i) => (i ? g.lineTo(X(e), Y(n)) : g.moveTo(X(e), Y(n)))); g.stroke();
      }
      g.lineWidth = 1; g.fillStyle = "#ffd9b3"; g.strokeStyle = "#d98a3a";
      g.beginPath(); geo.conflictArea.forEach(([e, n], i) => (i ? g.lineTo(X(e), Y(n)) : g.moveTo(X(e), Y(n))));
      g.closePath(); g.fill(); g.stroke();
    }
    g.fillStyle = "#555"; g.font = "11px system-ui";
    const scale = niceScale(R / 3);
    g.fillRect(10, H - 14, scale * k, 3); g.fillText(scale + " m", 12 + scale * k, H - 9);
    vehicles.forEach((v, i) => {
      if (v.latitude === null) return;
      const [e, n] = enu(v.latitude, v.longitude, c);
      const len = Math.max((v.length || 4.5) * k, 14), wid = Math.max(2.0 * k, 7);
      g.save(); g.translate(X(e), Y(n)); g.rotate(v.heading || 0);
      g.fillStyle = v.active ? colourOf.get(v.whoami) : "#b9bec5";
      g.fillRect(-wid / 2, -len / 2, wid, len);
      g.fillStyle = "#fff"; g.beginPath(); g.moveTo(0, -len / 2 + 1); g.lineTo(wid / 2 - 1, -len / 2 + wid);
      g.lineTo(-wid / 2 + 1, -len / 2 + wid); g.closePath(); g.fill();
      g.restore();
      g.fillStyle = v.active ? "#1d232b" : "#9aa3ad";
      const where = !siteFilter && v.sites && v.sites.length ? " @" + v.sites.join(",") : "";
      g.fillText(v.whoami + where, X(e) + 7, Y(n) - 7);
    });
  }

  function niceScale(x) { const p = Math.pow(10, Math.floor(Math.log10(x))); return [1, 2, 5, 10].map((m) => m * p).find((s) => s >= x) || x; }

  function cell(tr, text) { const td = document.createElement("td"); td.textContent = text; tr.appendChild(td); }
  function drawTable(vehicles) {
    const tbody = $("vehicles").querySelector("tbody");
    const rows = [];
    for (const v of vehicles) {
      const tr = document.createElement("tr");
      tr.dataset.whoami = v.whoami;
      tr.className = v.active ? "active" : "inactive";
      cell(tr, v.whoami);
      cell(tr, TYPES[v.vehicleType] || String(v.vehicleType));
      cell(tr, AUTOMATION[v.automation] || String(v.automation));
      cell(tr, Number(v.speed).toFixed(2));
      cell(tr, Number(v.proximity).toFixed(1));
      cell(tr, Number(v.pathPosition).toFixed(1));
      cell(tr, v.active ? "active" : "inactive");
      cell(tr, Number(v.latency).toFixed(1));
      cell(tr, String(v.localSequence));
      cell(tr, MODES[v.controlMode] || String(v.controlMode));
      cell(tr, (v.sites || []).join(", "));
      tr.lastChild.className = "site-only";
      tr.firstChild.style.borderLeft = "6px solid " + (colourOf.get(v.whoami) || "#999");
      rows.push(tr);
    }
    tbody.replaceChildren(...rows);
  }

  function drawRtt(shown) {
    const cv = $("rtt"), g = cv.getContext("2d"), W = cv.width, H = cv.height, L = 40, B = 18;
    g.clearRect(0, 0, W, H);
    const t1 = Date.now() / 1000, t0 = t1 - 30;
    let ymax = 10;
    for (const [who, s] of rtt) if (shown.has(who)) for (const [, y] of s) ymax = Math.max(ymax, y * 1.15);
    g.strokeStyle = "#e3e6ea"; g.fillStyle = "#555"; g.font = "11px system-ui";
    for (let i = 0; i <= 4; i++) {
      const y = H - B - ((H - B - 6) * i) / 4;
      g.beginPath(); g.moveTo(L, y); g.lineTo(W, y); g.stroke();
      g.fillText(((ymax * i) / 4).toFixed(0), 4, y + 4);
    }
    g.fillText("-30 s", L, H - 4); g.fillText("now", W - 24, H - 4);
    const legend = $("rtt-legend"); const items = [];
    for (const [who, s] of rtt) {
      if (!shown.has(who)) continue;
      g.strokeStyle = colourOf.get(who) || "#999"; g.lineWidth = 1.5; g.beginPath();
      s.forEach(([t, y], i) => {
        const X = L + ((t - t0) / 30) * (W - L), Y = H - B - (y / ymax) * (H - B - 6);
        i ? g.lineTo(X, Y) : g.moveTo(X, Y);
      });
      g.stroke();
      const span = document.createElement("span");
      const last = s.length ? s[s.length - 1][1].toFixed(1) + " ms" : "-";
      span.textContent = who + " " + last + "   ";
      span.style.color = colourOf.get(who) || "#999";
      items.push(span);
    }
    legend.replaceChildren(...items);
    g.lineWidth = 1;
  }

  connect();
  setInterval(draw, 500);
})();
